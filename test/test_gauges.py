"""Strain gauges and displacement sensors (vbi_twin.model.gauges) against closed forms."""

import numpy as np
import pytest

from vbi_twin.errors import FieldError
from vbi_twin.model.beam import Section, build_beam
from vbi_twin.model.gauges import DeckGauges
from vbi_twin.model.influence import static_influence_lines
from vbi_twin.model.modes import modal_analysis
from vbi_twin.scenario import build, run, scenario_from_mapping
from vbi_twin.scenario.modes_file import export_modes, load_modes

# a 28 m simply supported girder: EI = 3.06e10 N·m², 8 t/m
SEC = Section.from_poisson(E=3.4e10, nu=0.2, A=3.2, I=0.9, J=1.2, rho=2500.0, width=10.0)
EI = SEC.E * SEC.I
L = 28.0
C = -0.9          # bottom fibre, m below the neutral axis
P = 1.8e5         # N, an 18 t axle group


def _gauges(n_modes, beam=None, basis=None):
    beam = beam or build_beam([L], [28], SEC, ['pinned', 'roller'])
    basis = basis or modal_analysis(beam, 20)
    return DeckGauges.build(['strain_mid', 'disp_mid', 'strain_q'], ['strain', 'displacement', 'strain'],
                            [14.0, 14.0, 7.0], [0.0, 0.0, 0.0], [C, 0.0, C], basis.select(range(n_modes)),
                            basis, beam), basis


def test_static_midspan_load_gives_mc_over_ei_and_pl3_over_48ei():
    gauges, _ = _gauges(3)
    strain, disp, strain_q = gauges.static([14.0], 0.0, [P])
    M = P * L / 4
    assert strain == pytest.approx(-C * M / EI, rel=1e-9)          # bottom fibre in tension: ε > 0
    assert strain > 0
    assert disp == pytest.approx(-P * L**3 / (48 * EI), rel=1e-9)  # downward
    assert strain_q == pytest.approx(-C * (P / 2 * 7.0) / EI, rel=1e-9)
    # a load between nodes: the curvature at a node is still exact (Maxwell–Betti on the FE solution)
    a = 9.3
    strain_a = gauges.static([a], 0.0, [P])[0]
    assert strain_a == pytest.approx(-C * P * a * (L - 14.0) / L / EI, rel=1e-9)


def test_modal_series_converges_and_the_static_correction_makes_any_truncation_exact():
    """Static modal coordinates ξ_r = DMX_r² φ_r(load)·F/ω_r² of a midspan load: the modal series of the
    midspan strain is Σ_odd 1/n² (sum π²/8), of the displacement Σ_odd 1/n⁴ (π⁴/96); with the omitted
    modes' static share the output is exact at any truncation."""
    beam = build_beam([L], [112], SEC, ['pinned', 'roller'], torsion=False)
    basis = modal_analysis(beam, 15)
    for n in (1, 3, 5, 9, 15):
        gauges, _ = _gauges(n, beam, basis)
        kept = basis.select(range(n))
        xi = -P * kept.dmx**2 / kept.omega**2 * kept.shapes.values([14.0], 0.0)[0]
        modal = xi @ gauges.rows.T
        exact = gauges.static([14.0], 0.0, [P])
        corrected = gauges.values(xi[None], np.array([[14.0]]), np.zeros(1), np.array([[P]]))[0]
        np.testing.assert_allclose(corrected, exact, rtol=1e-9)
        odd = np.arange(1, n + 1, 2)
        strain_share = np.sum(1.0 / odd**2) / (np.pi**2 / 8)
        disp_share = np.sum(1.0 / odd**4) / (np.pi**4 / 96)
        assert modal[0] / exact[0] == pytest.approx(strain_share, abs=1e-3)
        assert modal[1] / exact[1] == pytest.approx(disp_share, abs=1e-5)
    assert 1 - strain_share > 0.025          # 15 modes still miss 2.6 % of the strain (0.01 % of the deflection)


def test_curvature_of_the_modes_against_sin_closed_form():
    beam = build_beam([L], [112], SEC, ['pinned', 'roller'], torsion=False)
    basis = modal_analysis(beam, 3)
    x = np.linspace(0.0, L, 57)
    k = basis.shapes.curvatures(x)
    for r, n in enumerate((1, 2, 3)):
        # unity-scaled sin(nπx/L) with the first large ordinate positive: w″ = −(nπ/L)² sin(nπx/L)
        exact = -(n * np.pi / L) ** 2 * np.sin(n * np.pi * x / L)
        np.testing.assert_allclose(k[:, r], exact, atol=2e-3 * (n * np.pi / L) ** 2)


def test_imported_modes_curvature_follows_the_beam(tmp_path):
    beam = build_beam([L], [56], SEC, ['pinned', 'roller'])
    basis = modal_analysis(beam, 5)
    path = export_modes(basis, tmp_path / 'girder.modes.npz')
    imported = load_modes(path)
    x = np.array([3.2, 7.0, 14.0, 20.5])
    bending = [i for i, k in enumerate(basis.kind) if k == 'bending']
    np.testing.assert_allclose(imported.shapes.curvatures(x)[:, bending], basis.shapes.curvatures(x)[:, bending],
                               atol=5e-3 * np.abs(basis.shapes.curvatures(x)[:, bending]).max())


def _scenario(speed=1.0, elements=28):
    return {
        'name': 'girder_gauges',
        'bridge': {'type': 'beam', 'spans': [L], 'elements_per_span': elements,
                   'section': {'E': 3.4e10, 'nu': 0.2, 'A': 3.2, 'I': 0.9, 'J': 1.2, 'rho': 2500, 'width': 10.0},
                   'supports': ['pinned', 'roller'], 'torsion': False},
        'modes': {'count': 10, 'selection': 'all', 'damping': {'type': 'modal', 'ratios': 0.02}},
        'vehicles': [{'type': 'moving_force', 'name': 'axle', 'loads': [P], 'speed': speed}],
        'road': {'type': 'smooth'},
        'simulation': {'dt': 0.02},
        'sensors': [{'name': 'midspan', 'x': 14.0},
                    {'name': 'midspan_strain', 'kind': 'strain', 'x': 14.0, 'z': C},
                    {'name': 'midspan_disp', 'kind': 'displacement', 'x': 14.0}],
    }


def test_slow_crossing_reads_the_static_closed_forms():
    """A force crawling over the span (1 m/s, f1 = 3.2 Hz): the simulated strain and displacement at
    midspan peak at M·c/EI and PL³/48EI (quasi-static within the dynamic ripple)."""
    outcome = run(build(scenario_from_mapping(_scenario())))
    built = outcome.built
    assert list(built.sensors) == ['midspan']                     # IMUs only
    assert built.gauges.names == ('midspan_strain', 'midspan_disp')
    values = outcome.gauge_history()
    assert values[:, 0].max() == pytest.approx(-C * P * L / 4 / EI, rel=2e-3)
    assert values[:, 1].min() == pytest.approx(-P * L**3 / (48 * EI), rel=2e-3)
    # the displacement sensor equals the modal displacement + the omitted modes' static share at the IMU
    imu_w = outcome.result.displacement([14.0])[:, 0]
    assert np.max(np.abs(values[:, 1] - imu_w)) < 2e-3 * np.abs(imu_w).max()
    peaks = outcome.summary()['sensors']
    assert peaks['midspan_strain']['kind'] == 'strain'
    assert peaks['midspan_strain']['max_abs_strain'] == pytest.approx(values[:, 0].max())


def test_strain_gauge_needs_a_fibre_and_only_gauges_take_one():
    data = _scenario()
    data['sensors'] = [{'name': 'g', 'kind': 'strain', 'x': 14.0}]
    with pytest.raises(FieldError, match=r'sensors\[0\]\.z'):
        scenario_from_mapping(data)
    data['sensors'] = [{'name': 'g', 'kind': 'strain', 'x': 14.0, 'z': 0.0}]
    with pytest.raises(FieldError, match='neutral axis'):
        scenario_from_mapping(data)
    data['sensors'] = [{'name': 'g', 'kind': 'displacement', 'x': 14.0, 'z': -0.5}]
    with pytest.raises(FieldError, match=r'sensors\[0\]\.z'):
        scenario_from_mapping(data)
    data['sensors'] = [{'name': 'g', 'kind': 'laser', 'x': 14.0}]
    with pytest.raises(FieldError, match='imu, strain, displacement'):
        scenario_from_mapping(data)


def test_static_influence_curvature_is_symmetric_in_load_and_output():
    beam = build_beam([L], [28], SEC, ['pinned', 'roller'])
    k = static_influence_lines(beam, [7.0, 14.0], 0.0, derivative=2)
    assert k.at([14.0])[0, 0] == pytest.approx(k.at([7.0])[0, 1], rel=1e-9)


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_bag_synth_writes_strain_and_displacement_topics(tmp_path, storage):
    """One crossing to a rosbag2 (both storages), read back with the bag reader: the documented types, frames
    and components, equal to the twin's readings at the bag's samples."""
    from vbi_twin.analysis.synth import SynthOptions, synth_bag
    from vbi_twin.analysis.twin import twin_signals
    from vbi_twin.bags.reader import bag_info, iter_raw, read_sensor
    from vbi_twin.bags.topics import POINT_STAMPED_TYPE, VECTOR3_STAMPED_TYPE
    from vbi_twin.scenario.loader import write_scenario

    path = write_scenario(_scenario(speed=20.0), tmp_path / 'girder.yaml')
    signals = twin_signals(path)
    assert set(signals.gauges) == {'midspan_strain', 'midspan_disp'}
    bag = tmp_path / f'bag_{storage}'
    synth_bag(signals, bag, SynthOptions(rate_hz=50.0, storage=storage, include_vehicle=False))
    info = bag_info(bag)
    assert info.topics['/bridge/strain/midspan_strain'].msgtype == VECTOR3_STAMPED_TYPE
    assert info.topics['/bridge/displacement/midspan_disp'].msgtype == POINT_STAMPED_TYPE
    strain = read_sensor(bag, '/bridge/strain/midspan_strain', 'strain')
    disp = read_sensor(bag, '/bridge/displacement/midspan_disp', 'displacement')
    n = strain.value.size
    np.testing.assert_allclose(strain.value, signals.gauges['midspan_strain'][:n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(disp.value, signals.gauges['midspan_disp'][:n], rtol=0, atol=1e-15)
    assert np.all(np.diff(strain.stamp_ns) == 20_000_000)
    assert strain.value.max() > 0 > disp.value.min()              # tension below, deflection down
    from vbi_twin.bags.cdr import TYPESTORE
    msg = next(iter_raw(bag, ['/bridge/strain/midspan_strain']))
    decoded = TYPESTORE.deserialize_cdr(msg.data, VECTOR3_STAMPED_TYPE)
    assert decoded.header.frame_id == 'strain_midspan_strain_synthetic'
    assert decoded.vector.y == decoded.vector.z == 0.0


def test_bag_synth_record_carries_the_gauges(tmp_path):
    """A record (the deck stepped through rest, the crossing and free vibration): a 1 m/s force peaks the
    midspan strain at M·c/EI and the displacement at PL³/48EI; at rest both read 0."""
    from vbi_twin.analysis.synth import SynthOptions, VehicleEvent, synth_record
    from vbi_twin.bags.reader import read_sensor

    built = build(scenario_from_mapping(_scenario(speed=1.0)))
    bag = tmp_path / 'record'
    synth_record(built, [VehicleEvent(3.0, 1.0)], bag, SynthOptions(rate_hz=50.0, include_vehicle=False), 35.0)
    strain = read_sensor(bag, '/bridge/strain/midspan_strain', 'strain').value
    disp = read_sensor(bag, '/bridge/displacement/midspan_disp', 'displacement').value
    assert strain.max() == pytest.approx(-C * P * L / 4 / EI, rel=2e-3)
    assert disp.min() == pytest.approx(-P * L**3 / (48 * EI), rel=2e-3)
    assert np.abs(strain[:100]).max() < 1e-9 * strain.max() and np.abs(disp[:100]).max() < 1e-9 * -disp.min()


def test_twin_external_takes_the_kind_from_the_scenario(tmp_path):
    """``twin --external TOPIC=SENSOR``: an IMU pairs as with --external-imu; a strain gauge is refused naming
    the flag (not paired live yet), and so is a sensor the scenario does not have."""
    import argparse

    from vbi_twin.cli.twin import options_from_args, register
    from vbi_twin.scenario.loader import write_scenario
    path = str(write_scenario(_scenario(), tmp_path / 'girder.yaml'))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest='command'))
    opts = options_from_args(parser.parse_args(['twin', path, '--external', '/site/imu=midspan']))
    monitor = opts.node_params['monitor_node']
    assert monitor['external_imu_topics'] == ['/site/imu'] and monitor['external_imu_sensors'] == ['midspan']
    for sensor, text in (('midspan_strain', 'strain sensor'), ('nowhere', 'no scenario sensor')):
        with pytest.raises(FieldError, match=text) as err:
            options_from_args(parser.parse_args(['twin', path, '--external', f'/site/g={sensor}']))
        assert err.value.field == '--external'


def test_modes_file_curvature_shapes_at_the_gauges(tmp_path):
    """A modes file may give each mode's mass-normalised curvature at the gauges (``curvature_x``,
    ``curvature_shapes``, in its own units): read there exactly (mm and t here), the spline elsewhere."""
    import yaml
    beam = build_beam([L], [28], SEC, ['pinned', 'roller'], torsion=False)
    basis = modal_analysis(beam, 6)
    path = export_modes(basis, tmp_path / 'girder.modes.yaml', y_lines=(0.0,))
    data = yaml.safe_load(path.read_text())
    gauges_x = np.array([7.0, 14.0])
    exact = basis.shapes.curvatures(gauges_x) * basis.dmx                 # mass-normalised, 1/(m²·sqrt(kg))
    data['units'] = {'length': 'mm', 'mass': 't', 'frequency': 'Hz'}
    data['x'] = (np.asarray(data['x']) * 1e3).tolist()
    data['support_x'] = (np.asarray(data['support_x']) * 1e3).tolist()
    data['mode_shapes'] = (np.asarray(data['mode_shapes']) * np.sqrt(1e3)).tolist()
    data['curvature_x'] = (gauges_x * 1e3).tolist()
    data['curvature_shapes'] = (exact.T * 1e-6 * np.sqrt(1e3)).tolist()   # per mm², per sqrt(t)
    path.write_text(yaml.safe_dump(data))
    imported = load_modes(path)
    np.testing.assert_allclose(imported.shapes.curvatures(gauges_x), basis.shapes.curvatures(gauges_x),
                               rtol=1e-9, atol=1e-12)
    kept = imported.shapes.select([0, 2])
    np.testing.assert_allclose(kept.curvatures(gauges_x), basis.shapes.curvatures(gauges_x)[:, [0, 2]],
                               rtol=1e-9, atol=1e-12)
    data['curvature_shapes'] = data['curvature_shapes'][:3]
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(FieldError, match='curvature_shapes: must have shape'):
        load_modes(path)


@pytest.mark.slow          # 11 s: four crossings simulated, two bags compared
def test_bag_compare_takes_the_strain_gauge_and_displacement_sensor(tmp_path):
    """``bag compare``: the gauges are compared beside the IMUs, in their own units; the twin's own bag
    matches them (correlation > 0.999), and a truck 30 % heavier reads a strain peak 1.3× the twin's
    (the quasi-static strain is proportional to the weight)."""
    from vbi_twin.analysis.compare import CompareOptions, compare_bag
    from vbi_twin.analysis.synth import SynthOptions, synth_bag
    from vbi_twin.analysis.twin import twin_signals
    from vbi_twin.scenario.loader import write_scenario

    nominal = write_scenario(_scenario(speed=20.0), tmp_path / 'nominal.yaml')
    heavy_data = _scenario(speed=20.0)
    heavy_data['vehicles'][0]['loads'] = [1.3 * P]
    heavy = write_scenario(heavy_data, tmp_path / 'heavy.yaml')
    twin = twin_signals(nominal, tail_s=2.0)
    opts = SynthOptions(rate_hz=100.0, noise_std=1e-3, strain_noise_std=2e-7, displacement_noise_std=1e-5,
                        delay_s=1.0, include_vehicle=False, seed=2)
    results = {}
    for label, path in (('same', nominal), ('heavy', heavy)):
        synth_bag(twin_signals(path, tail_s=2.0), tmp_path / label, opts)
        results[label] = compare_bag(tmp_path / label, twin, CompareOptions(align='xcorr', lowpass_hz=None))
    same = results['same'].to_json()['sensors']
    assert same['midspan_strain']['kind'] == 'strain' and same['midspan_strain']['unit'] == 'm/m'
    assert same['midspan_disp']['kind'] == 'displacement' and 'rest_level' in same['midspan_disp']
    for name in ('midspan_strain', 'midspan_disp'):
        assert same[name]['correlation'] > 0.999, name
        assert same[name]['peak_ratio'] == pytest.approx(1.0, abs=0.02), name
        assert results['heavy'].sensors[name].peak_ratio == pytest.approx(1.3, rel=0.02), name
