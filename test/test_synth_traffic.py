"""Realistic traffic records: the engine's numbers through the block-wise generator, logger imperfections
as stated, the truth sidecar, the generator's traffic and the command line."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from vbi_twin import cli
from vbi_twin.analysis import synth_traffic as st
from vbi_twin.analysis.synth import SensorBias, SynthOptions, record_settings
from vbi_twin.analysis.twin import load_built
from vbi_twin.bags.reader import bag_info, read_imu
from vbi_twin.bags.topics import imu_topic
from vbi_twin.errors import FieldError
from vbi_twin.model.coupling import Traffic, simulate, simulate_from_state
from vbi_twin.model.kinematics import VehiclePath
from vbi_twin.model.roughness import iso8608_profile
from vbi_twin.signals.dsp import antialias

SCENARIO = Path(__file__).resolve().parent.parent / 'config' / 'traffic_girder_28m.yaml'
G = 9.80665


@pytest.fixture(scope='module')
def built():
    return load_built(str(SCENARIO), None, ['modes.count=6'])


def _model(built, preset, scale=1.0):
    tv = st.TrafficVehicle(0.0, 20.0, vehicle=preset, load_scale=scale)
    return st._vehicle_model(tv, 0, G)[0]


def test_simulate_from_rest_is_simulate(built):
    """From the deck at rest, the block-wise continuation is the crossing of ``simulate``, bit for bit
    (the same fused kernel), across block boundaries."""
    truck = _model(built, 'truck3')
    road = iso8608_profile('B', -80, 110, seed=2)
    path = VehiclePath(x0=-10.0, speed=18.0, y=-2.0)
    traffic = Traffic((truck,), (path,), road)
    dt, n = 1 / 1024, 2600
    ref = simulate(built.bridge, traffic, dt, n * dt)
    m = built.bridge.omega.size
    parts = list(simulate_from_state(built.bridge, traffic, dt, 0, n, np.zeros(m), np.zeros(m), block=700))
    assert [p[0] for p in parts] == [0, 1, 701, 1401, 2101]
    xi = np.concatenate([p[1] for p in parts])
    assert xi.shape == ref.xi.shape and np.array_equal(xi, ref.xi)


def test_blockwise_decimation_joins_seamlessly():
    """Filtering on overlapping windows and keeping every q-th sample equals filtering the whole record."""
    rng = np.random.default_rng(0)
    q, rate = 8, 128.0
    n_fine = 8 * (3 * st._BLOCK_BAG + 123) + 1
    full = rng.standard_normal((n_fine, 2)).cumsum(axis=0) * 1e-3 + rng.standard_normal((n_fine, 2))
    sizes = rng.integers(1, 40_000, 200)
    edges = np.unique(np.concatenate([[0], np.cumsum(sizes)[np.cumsum(sizes) < n_fine], [n_fine]]))
    chunks = ((int(a), full[a:b]) for a, b in zip(edges[:-1], edges[1:], strict=True))
    out = np.concatenate(list(st._decimated(chunks, q, q * rate, rate, n_fine)))
    ref = antialias(full, q * rate, rate, 0.4 * rate)[::q]
    assert out.shape == ref.shape
    assert np.max(np.abs(out - ref)) < 1e-9 * np.max(np.abs(ref))


def test_record_is_the_engine_crossing_of_the_group(built, tmp_path):
    """No noise, ambient or logger: the bag holds the coupled crossing of a meeting pair (a forward 3-axle
    truck and a reverse tractor–semitrailer on the deck together), as ``simulate`` of both vehicles gives it,
    low-passed and sampled at the bag rate; the truth says they overlap."""
    traffic = [st.TrafficVehicle(4.0, 20.0, 'forward', vehicle='truck3', load_scale=0.9),
               st.TrafficVehicle(4.4, 24.0, 'reverse', vehicle='semi5')]
    lanes = (st.Lane(-2.25, 'forward', 'smooth'), st.Lane(2.25, 'reverse', 'smooth'))
    report = st.synth_traffic_record(built, traffic, tmp_path / 'bag', SynthOptions(storage='sqlite3'), 12.0,
                                     lanes=lanes, runup_s=2.0)
    rate, q = report.rate_hz, round(1 / (report.rate_hz * report.dt_s))
    models = [_model(built, 'truck3', 0.9), _model(built, 'semi5')]
    # each starts its 2 s run-up at t_enter − 2 (the same float: an entry at a support is a switch)
    paths = [VehiclePath(x0=-float(models[0].contact_x.max()) - 40.0, speed=20.0, y=-2.25, t_start=4.0 - 2.0),
             VehiclePath(x0=28.0 + float(models[1].contact_x.max()) + 48.0, speed=24.0, y=2.25, t_start=4.4 - 2.0,
                         direction='reverse')]
    res = simulate(built.bridge, Traffic(tuple(models), tuple(paths)), report.dt_s, 12.0)
    truth = st.read_truth(report.truth_path)
    assert [v['overlaps_with'] for v in truth['vehicles']] == [[1], [0]]
    assert truth['vehicles'][1]['direction'] == 'reverse' and truth['vehicles'][1]['n_axles'] == 5
    for name, (x, y) in built.sensors.items():
        imu = read_imu(tmp_path / 'bag', imu_topic(name))
        ref = antialias(res.acceleration([x], y)[:, 0], rate * q, rate, 0.4 * rate)[::q]
        got = imu.linear_acceleration[:, 2] - G
        assert got.size == ref.size == 12 * 128 + 1
        assert np.max(np.abs(got - ref)) < 1e-6 * np.max(np.abs(ref))
        assert np.array_equal(imu.stamp_ns, truth['epoch_ns'] + np.rint(np.arange(got.size) * 1e9 / rate))


def test_logger_imperfections_are_as_stated(built, tmp_path):
    """Drops, a gap, jitter, tilt and bias show in the bag as stated, and the sidecar counts them."""
    traffic = [st.TrafficVehicle(3.0, 22.0, vehicle='truck2')]
    logger = st.LoggerOptions(jitter_ms=2.0, drop_fraction=0.05, gaps=(st.Gap(10.0, 2.0),),
                              tilt=(st.SensorTilt('quarter_span', 5.0),))
    opts = SynthOptions(noise_std=1e-3, ambient_rms=2e-3, seed=3, bias=(SensorBias('midspan', 0.05),))
    report = st.synth_traffic_record(built, traffic, tmp_path / 'bag', opts, 40.0, logger)
    truth = st.read_truth(report.truth_path)
    assert truth['epoch_ns'] == st.DEFAULT_EPOCH_NS            # 2026, not 1970
    n = 40 * 128 + 1
    for name in built.sensors:
        imu = read_imu(tmp_path / 'bag', imu_topic(name))
        t = (imu.stamp_ns - truth['epoch_ns']) * 1e-9
        assert not np.any((t > 10.01) & (t < 11.99))           # the gap
        in_gap = 2 * 128
        kept = imu.stamp_ns.size
        assert truth['sensors'][name]['written'] == kept
        assert truth['sensors'][name]['dropped'] == n - kept
        drop_rate = (n - in_gap - kept) / (n - in_gap)
        assert abs(drop_rate - 0.05) < 4 * math.sqrt(0.05 * 0.95 / n)      # binomial, 4σ
        jitter_ms = (t - np.rint(t * 128) / 128) * 1e3       # mod the period: a robust spread (MAD)
        assert 1.4826 * np.median(np.abs(jitter_ms)) == pytest.approx(2.0, rel=0.1)
        assert np.all(np.diff(imu.stamp_ns) > 0)
        acc = imu.linear_acceleration
        if name == 'quarter_span':
            assert np.median(acc[:, 0] / acc[:, 2]) == pytest.approx(math.tan(math.radians(5.0)), rel=1e-9)
        else:
            assert np.all(acc[:, 0] == 0)
    assert record_settings(tmp_path / 'bag')['traffic'][0]['preset'] == 'truck2'
    assert bag_info(tmp_path / 'bag').synthetic


def test_ambient_is_stationary_at_the_stated_rms():
    """The ambient's exact stationary start and scale: 40 independent starts have the stated RMS at the DAF
    point in their first sample (no warm-up transient), and a 20 min run has it over time."""
    heavy = load_built(str(SCENARIO), None, ['modes.count=6', 'modes.damping.ratios=0.08'])
    point = heavy.bridge.shapes.values(np.array([heavy.daf_point[0]]), heavy.daf_point[1])
    first = np.array([st._Ambient(heavy, 128.0, 0.01, np.random.default_rng(s), point).next(1, 1)[0, 0]
                      for s in range(400)])
    assert np.sqrt(np.mean(first**2)) == pytest.approx(0.01, rel=4 * np.sqrt(0.5 / 400))
    long = st._Ambient(heavy, 128.0, 0.01, np.random.default_rng(7), point).next(128 * 1200, 1)[:, 0]
    assert np.sqrt(np.mean(long**2)) == pytest.approx(0.01, rel=0.03)


def test_generator_traffic(built):
    """Seeded: the same seed gives the same traffic; both directions, the mix's types, a lane headway."""
    gen = st.TrafficGenerator(duration_s=3600.0, arrival_rate_per_h=120.0, seed=5)
    a, b = gen.vehicles(built), gen.vehicles(built)
    assert a == b and 90 <= len(a) <= 150                     # Poisson(120): 120 ± 2.7σ
    assert {v.direction for v in a} == {'forward', 'reverse'}
    assert {v.vehicle for v in a} == set(st.DEFAULT_MIX)
    for d in ('forward', 'reverse'):
        t = np.array([v.t_enter_s for v in a if v.direction == d])
        assert np.all(np.diff(t) >= gen.min_headway_s - 1e-9)
    assert gen.vehicles(built) != st.TrafficGenerator(duration_s=3600.0, seed=6).vehicles(built)


def test_truck_truth_masses(built, tmp_path):
    """The sidecar's axle loads are the model's static loads and sum to g × gross mass."""
    traffic = [st.TrafficVehicle(2.0, 20.0, vehicle=p, load_scale=0.8) for p in ('truck4',)]
    report = st.synth_traffic_record(built, traffic, tmp_path / 'bag', SynthOptions(), 8.0)
    v = report.vehicles[0]
    preset = st.TRAFFIC_PRESETS['truck4']
    assert v['axle_loads_n'] == pytest.approx(np.array(preset['axle_loads']) * 0.8, rel=1e-12)
    assert v['gross_mass_kg'] * G == pytest.approx(sum(v['axle_loads_n']), rel=1e-12)
    assert v['axle_spacing_m'] == pytest.approx(preset['axle_spacing'], rel=1e-12)


@pytest.mark.parametrize('kwargs,field', [
    (dict(logger=st.LoggerOptions(jitter_ms=5.0)), 'jitter_ms'),
    (dict(logger=st.LoggerOptions(drop_fraction=0.7)), 'drop_fraction'),
    (dict(logger=st.LoggerOptions(tilt=(st.SensorTilt('nowhere', 1.0),))), 'tilt[0].sensor'),
    (dict(lanes=(st.Lane(9.0, 'forward'),)), 'lane[0].y_m'),
    (dict(lanes=(st.Lane(1.0, 'forward', 'Z'),)), 'lane[0].road_class'),
    (dict(traffic=[st.TrafficVehicle(2.0, 20.0, vehicle='bus')]), 'traffic[0].vehicle'),
    (dict(traffic=[st.TrafficVehicle(2.0, 20.0, 'reverse')], lanes=(st.Lane(1.0, 'forward'),)),
     'traffic[0].direction'),
    (dict(traffic=[st.TrafficVehicle(9.0, 20.0)]), 'traffic[0].t_enter'),
])
def test_bad_input_names_the_field(built, tmp_path, kwargs, field):
    args = dict(traffic=[st.TrafficVehicle(2.0, 20.0)], logger=st.LoggerOptions()) | kwargs
    traffic = args.pop('traffic')
    with pytest.raises(FieldError) as err:
        st.synth_traffic_record(built, traffic, tmp_path / 'bag', SynthOptions(), 10.0, **args)
    assert err.value.field == field
    assert not (tmp_path / 'bag').exists()


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_traffic_file(tmp_path, capsys):
    traffic = tmp_path / 'traffic.yaml'
    traffic.write_text('vehicles:\n'
                       '  - {t_enter: 2.0, speed: 21.0, vehicle: truck5, load_scale: 0.7}\n'
                       '  - {t_enter: 2.5, speed: 19.0, direction: reverse, vehicle: car}\n'
                       '  - {t_enter: 6.0, speed: 25.0, direction: reverse, lane_y: 1.0,\n'
                       '     vehicle: {type: truck, axle_loads: [5e4, 9e4], axle_spacing: [4.2], wheel_masses: 800,\n'
                       '               k_suspension: 6e5, k_tyre: 3e6, c_suspension: 2e4}}\n', encoding='utf-8')
    out = tmp_path / 'bag'
    code, stdout, _ = run_cli(capsys, *['bag', 'synth', str(SCENARIO), '--out', str(out), '--traffic', str(traffic),
                               '--set', 'modes.count=6', '--lane', 'forward,-2.25,B',
                               '--lane', 'reverse,2.25,C', '--jitter-ms', '1', '--json'])
    assert code == 0
    data = json.loads(stdout)
    truth = st.read_truth(data['truth'])
    assert truth['duration_s'] == pytest.approx(6.0 + 68.0 / 25.0 + 5.0, abs=1 / 128)   # default: last off + 5 s
    assert [v['direction'] for v in truth['vehicles']] == ['forward', 'reverse', 'reverse']
    assert [v['lane_y_m'] for v in truth['vehicles']] == [-2.25, 2.25, 1.0]
    assert truth['vehicles'][2]['preset'] == 'custom' and truth['vehicles'][0]['overlaps_with'] == [1]
    assert truth['lanes'][1] == {'y_m': 2.25, 'direction': 'reverse', 'road_class': 'C'}
    code, _, stderr = run_cli(capsys, *['bag', 'synth', str(SCENARIO), '--out', str(tmp_path / 'b2'),
                                        '--arrival-rate', '60', '--duration', '30', '--vehicle-mix', 'car=1,lorry=2'])
    assert code == 2 and 'vehicle_mix' in stderr


def test_each_lane_has_its_own_road(built, tmp_path):
    """A vehicle rides its own lane's profile: the other lane's class changes nothing, its own does."""
    traffic = [st.TrafficVehicle(2.0, 22.0, 'forward', vehicle='truck2')]

    def midspan(name, lanes):
        st.synth_traffic_record(built, traffic, tmp_path / name, SynthOptions(), 7.0, lanes=lanes, runup_s=2.0)
        return read_imu(tmp_path / name, imu_topic('midspan')).linear_acceleration[:, 2] - G

    smooth = midspan('a', (st.Lane(-2.25, 'forward', 'smooth'), st.Lane(2.25, 'reverse', 'smooth')))
    other_rough = midspan('b', (st.Lane(-2.25, 'forward', 'smooth'), st.Lane(2.25, 'reverse', 'D')))
    own_rough = midspan('c', (st.Lane(-2.25, 'forward', 'C'), st.Lane(2.25, 'reverse', 'smooth')))
    assert np.array_equal(smooth, other_rough)
    assert np.max(np.abs(own_rough - smooth)) > 0.1 * np.max(np.abs(smooth))


def test_nominal_scenario_differs_from_the_generator_where_it_should():
    """config/traffic_girder_28m_nominal.yaml is the user's model of the generator's bridge: same deck and
    sensors, other damping, vehicle model and road (so a fit on the records commits no inverse crime)."""
    from vbi_twin.scenario import load_scenario
    gen = load_scenario(SCENARIO)
    nominal = load_scenario(SCENARIO.with_name('traffic_girder_28m_nominal.yaml'))
    assert nominal.bridge == gen.bridge and nominal.sensors == gen.sensors
    assert nominal.modes.damping != gen.modes.damping
    assert nominal.vehicles[0].type not in ('truck', 'tractor_semitrailer') and nominal.road.type == 'smooth'


def test_position_of_a_chosen_reverse_vehicle(built, tmp_path):
    """``position_vehicle`` (``--position-vehicle I``) writes vehicle/position of that vehicle only, from its
    run-up to its exit: decreasing at −speed for a reverse truck, its front axle at x = L at its entry;
    the IMU messages are those of the record without it, byte for byte."""
    from vbi_twin.bags.reader import iter_raw, read_positions
    traffic = [st.TrafficVehicle(4.0, 22.0, vehicle='truck2'),
               st.TrafficVehicle(5.0, 18.0, 'reverse', vehicle='truck3')]
    opts = SynthOptions(noise_std=1e-3, ambient_rms=2e-3, seed=4)
    logger = st.LoggerOptions(jitter_ms=1.0, drop_fraction=0.02)
    plain = st.synth_traffic_record(built, traffic, tmp_path / 'plain', opts, 12.0, logger)
    report = st.synth_traffic_record(built, traffic, tmp_path / 'pos', opts, 12.0, logger, position_vehicle=1)
    truth = st.read_truth(report.truth_path)
    rev = truth['vehicles'][1]
    assert rev['direction'] == 'reverse' and truth['position_vehicle'] == 1
    pos = read_positions(tmp_path / 'pos')
    t = (pos.stamp_ns - truth['epoch_ns']) * 1e-9
    assert report.topics['/vehicle/position'] == pos.x.size
    assert t[0] == pytest.approx(rev['t_enter_s'] - 3.0, abs=1 / 128) and t[-1] <= rev['t_exit_s']
    assert np.all(np.diff(pos.x) < 0)
    assert np.polyfit(t, pos.x, 1)[0] == pytest.approx(-18.0, rel=1e-9)
    front = float(np.max(_model(built, 'truck3').contact_x))
    assert np.interp(rev['t_enter_s'], t, pos.x) == pytest.approx(built.deck_length + front, abs=1e-6)
    imu = [[(m.topic, m.timestamp_ns, m.data) for m in iter_raw(tmp_path / b) if m.topic.startswith('/bridge')]
           for b in ('plain', 'pos')]
    assert imu[0] == imu[1] and len(imu[0]) == sum(v for k, v in plain.topics.items() if k.startswith('/bridge'))
    with pytest.raises(FieldError) as err:
        st.synth_traffic_record(built, traffic, tmp_path / 'bad', opts, 12.0, position_vehicle=2)
    assert err.value.field == 'position_vehicle'
