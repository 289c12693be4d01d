"""Imported-modes files (vbi_twin.scenario.modes_file): round trip against the built-in beam, validation."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from vbi_twin.errors import FieldError
from vbi_twin.model.beam import Section, build_beam
from vbi_twin.model.modes import ModalBasis, ModeShapes, modal_analysis
from vbi_twin.scenario.modes_file import (
    FORMAT,
    ImportedModeShapes,
    export_modes,
    load_modes,
    modes_from_mapping,
)

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / 'config' / 'modes' / 'three_span_girder.modes.yaml'

# the bridge of the shipped example (docs/modes_file.md)
GIRDER = Section.from_poisson(E=3.4e10, nu=0.2, A=3.2, I=0.9, J=1.2, rho=2500.0, width=10.0)
SPANS = [20.0, 30.0, 20.0]
H = 1.0  # element length, m


@pytest.fixture(scope='module')
def girder_modes():
    beam = build_beam(SPANS, [20, 30, 20], GIRDER, ['pinned', 'pinned', 'pinned', 'roller'])
    return beam, modal_analysis(beam, 12, damping=0.02)


def wavenumbers(basis):
    """Local wavenumber k (1/m) of each mode: Euler bending ω = k² sqrt(EI/m), torsion ω = k sqrt(GJ/ρIp)."""
    bend = np.sqrt(basis.omega / np.sqrt(GIRDER.E * GIRDER.I / (GIRDER.rho * GIRDER.A)))
    tors = basis.omega / np.sqrt(GIRDER.G * GIRDER.J / (GIRDER.rho * GIRDER.polar_moment))
    return np.where(np.array(basis.kind) == 'torsion', tors, bend)


def interpolation_bounds(basis):
    """Largest admissible |imported − built-in| per mode, for values and slopes, from interpolation theory.

    Bending: both are cubic interpolants of a shape with |f''''| = k⁴|f| ≤ k⁴ (unity scaling). Hermite error
    ≤ h⁴/384·|f''''|, cubic spline ≤ 5/384·h⁴|f''''| (Hall & Meyer 1976); slopes ≤ h³/24 and h³/(72√3),
    doubled for the not-a-knot ends. Torsion: the FE twist is piecewise linear (error ≤ h²/8·|θ''|, slope
    ≤ h/2·|θ''|, |θ''| = k²|θ|) while the file spline is cubic."""
    k = wavenumbers(basis)
    torsion = np.array(basis.kind) == 'torsion'
    val = np.where(torsion, (k * H) ** 2 / 8 + 6 / 384 * (k * H) ** 4, 6 / 384 * (k * H) ** 4)
    slope = np.where(torsion, k**2 * H / 2 + 0.1 * k**4 * H**3, 0.1 * k**4 * H**3)
    return val, slope


@pytest.mark.slow
@pytest.mark.parametrize('ext', ['yaml', 'json', 'npz'])
def test_round_trip_matches_built_in_beam(girder_modes, tmp_path, ext):
    _, built = girder_modes
    path = export_modes(built, tmp_path / f'girder.modes.{ext}')
    imported = load_modes(path)
    assert isinstance(imported, ModalBasis) and isinstance(imported.shapes, ImportedModeShapes)
    assert isinstance(imported.shapes, ModeShapes)
    np.testing.assert_allclose(imported.omega, built.omega, rtol=4e-16)  # Hz written in full precision
    np.testing.assert_allclose(imported.dmx, built.dmx, rtol=1e-14)  # same deck grid → same DMX
    np.testing.assert_allclose(imported.modal_mass, built.modal_mass, rtol=1e-13)
    np.testing.assert_array_equal(imported.zeta, built.zeta)
    assert imported.kind == built.kind
    # at the nodes, for any y between the edges, both are w + y·θ (linear in y): equal to round-off
    for y in (-5.0, -1.7, 0.0, 2.2, 5.0):
        np.testing.assert_allclose(imported.shapes.node_values(y), built.shapes.node_values(y), atol=1e-13)
    # between nodes: within the interpolation-theory bounds
    rng = np.random.default_rng(11)
    x = rng.uniform(0, 70, 5000)
    y = rng.uniform(-5, 5, 5000)
    val_bound, slope_bound = interpolation_bounds(built)
    dv = np.abs(imported.shapes.values(x, y) - built.shapes.values(x, y)).max(axis=0)
    ds = np.abs(imported.shapes.slopes(x, y) - built.shapes.slopes(x, y)).max(axis=0)
    assert np.all(dv <= val_bound), (dv, val_bound)
    assert np.all(ds <= slope_bound), (ds, slope_bound)
    bending = np.array(built.kind) == 'bending'
    assert dv[bending].max() < 2e-4  # bending modes agree to 0.02 % of the unity peak at 1 m nodes


def test_imported_slopes_are_derivatives_and_off_deck_is_zero(girder_modes, tmp_path):
    _, built = girder_modes
    shapes = load_modes(export_modes(built, tmp_path / 'g.modes.npz')).shapes
    rng = np.random.default_rng(2)
    x = rng.uniform(0.5, 69.5, 200)
    x = x[np.min(np.abs(x[:, None] - np.array([20.0, 50.0])[None, :]), axis=1) > 1e-3]
    h = 1e-6
    fd = (shapes.values(x + h, 1.3) - shapes.values(x - h, 1.3)) / (2 * h)
    np.testing.assert_allclose(shapes.slopes(x, 1.3), fd, atol=1e-6)
    off = np.array([-0.1, 70.1, 1e3])
    assert not shapes.on_deck(off).any()
    assert np.all(shapes.values(off, 0.0) == 0) and np.all(shapes.slopes(off, 0.0) == 0)
    # y beyond the edge lines is clamped to the edge
    np.testing.assert_array_equal(shapes.values(x, 9.0), shapes.values(x, 5.0))
    # select keeps the chosen modes
    sub = shapes.select([3, 0])
    np.testing.assert_array_equal(sub.values(x, 0.7), shapes.values(x, 0.7)[:, [3, 0]])


def test_single_line_file_interpolates_along_x(girder_modes, tmp_path):
    _, built = girder_modes
    bending = built.select([i for i, k in enumerate(built.kind) if k == 'bending'])
    imported = load_modes(export_modes(bending, tmp_path / 'line.modes.yaml', y_lines=[0.0]))
    np.testing.assert_allclose(imported.dmx, bending.dmx, rtol=1e-14)  # bending: the peak is on the centreline
    x = np.linspace(0, 70, 1001)
    val_bound, _ = interpolation_bounds(bending)
    assert np.all(np.abs(imported.shapes.values(x, 3.0) - bending.shapes.values(x, 0.0)).max(axis=0) <= val_bound)
    np.testing.assert_array_equal(imported.shapes.values(x, 3.0), imported.shapes.values(x, -2.0))


def test_spline_reproduces_a_cubic_exactly():
    # not-a-knot cubic splines reproduce cubic polynomials; linear in y between lines
    x = np.linspace(0.0, 12.0, 9)
    f = lambda x: 0.01 * x**3 - 0.2 * x**2 + x + 0.5  # noqa: E731
    xs = np.concatenate([x, x])
    ys = np.repeat([-1.0, 1.0], x.size)
    shapes = np.concatenate([f(x), 3.0 * f(x)])[None, :]  # line y=+1 is 3× line y=−1
    basis = modes_from_mapping({'format': FORMAT, 'units': {'length': 'm', 'mass': 'kg', 'frequency': 'Hz'},
                                'x': xs, 'y': ys, 'frequencies_hz': [2.0], 'mode_shapes': shapes})
    dmx = 3.0 * np.abs(f(x)).max()
    np.testing.assert_allclose(basis.dmx, dmx)
    xt = np.linspace(0.0, 12.0, 97)
    np.testing.assert_allclose(basis.shapes.values(xt, 0.0)[:, 0], 2.0 * f(xt) / dmx, rtol=1e-12)
    df = 0.03 * xt**2 - 0.4 * xt + 1
    np.testing.assert_allclose(basis.shapes.slopes(xt, 0.5)[:, 0], 2.5 * df / dmx, rtol=1e-10, atol=1e-13)


def test_units_mm_and_tonnes_are_converted():
    # ANSYS mm–t–s: x in mm, mass-normalised ordinates in 1/sqrt(t) = 1/sqrt(1000 kg)
    x = np.linspace(0.0, 10.0, 11)
    phi = np.sin(np.pi * x / 10.0)[None, :] * 0.05
    common = {'format': FORMAT, 'y': np.zeros(11), 'frequencies_hz': [3.0]}
    si = modes_from_mapping({**common, 'units': {'length': 'm', 'mass': 'kg', 'frequency': 'Hz'}, 'x': x,
                             'mode_shapes': phi})
    mm_t = modes_from_mapping({**common, 'units': {'length': 'mm', 'mass': 't', 'frequency': 'Hz'},
                               'x': x * 1000.0, 'mode_shapes': phi * np.sqrt(1000.0)})
    np.testing.assert_allclose(mm_t.shapes.node_x, si.shapes.node_x, rtol=1e-15)
    np.testing.assert_allclose(mm_t.dmx, si.dmx, rtol=1e-14)
    np.testing.assert_allclose(mm_t.modal_mass, 400.0, rtol=1e-12)  # 1/0.05²


def test_damping_override_and_kind_labels(girder_modes, tmp_path):
    _, built = girder_modes
    path = export_modes(built, tmp_path / 'g.modes.json', include_damping=False)
    assert np.all(load_modes(path).zeta == 0)
    np.testing.assert_array_equal(load_modes(path, damping=0.03).zeta, np.full(12, 0.03))


@pytest.mark.slow
def test_shipped_example_is_the_documented_bridge(girder_modes):
    beam, built = girder_modes
    assert SHIPPED.stat().st_size < 300_000
    shipped = load_modes(SHIPPED)
    assert shipped.n_modes == 12 and {'bending', 'torsion'} <= set(shipped.kind)
    np.testing.assert_allclose(shipped.omega, built.omega, rtol=1e-9)
    np.testing.assert_allclose(shipped.dmx, built.dmx, rtol=1e-7)
    np.testing.assert_array_equal(shipped.shapes.line_y, [-5.0, 0.0, 5.0])
    np.testing.assert_allclose(shipped.zeta, 0.02)
    x = np.linspace(0, 70, 141)
    np.testing.assert_allclose(shipped.shapes.node_values(5.0), built.shapes.node_values(5.0), atol=1e-7)
    val_bound, _ = interpolation_bounds(built)
    assert np.all(np.abs(shipped.shapes.values(x, -2.5) - built.shapes.values(x, -2.5)).max(axis=0)
                  <= val_bound + 1e-7)
    # first mode: symmetric bending, 4.822 Hz, peak in the 30 m main span
    assert shipped.kind[0] == 'bending'
    np.testing.assert_allclose(shipped.frequencies_hz[0], 4.8222552, rtol=1e-7)
    assert 20 < beam.node_x[np.argmax(shipped.shapes.node_values(0.0)[:, 0])] < 50


# ------------------------------------------------------------------------------------------ validation

def _valid():
    x = np.linspace(0.0, 10.0, 11)
    return {'format': FORMAT, 'units': {'length': 'm', 'mass': 'kg', 'frequency': 'Hz'},
            'x': np.concatenate([x, x]).tolist(), 'y': [-1.0] * 11 + [1.0] * 11,
            'frequencies_hz': [2.0, 8.0],
            'mode_shapes': np.vstack([np.tile(np.sin(np.pi * x / 10), 2), np.tile(np.sin(2 * np.pi * x / 10), 2)]
                                     ).tolist(),
            'damping_ratios': [0.01, 0.02]}


@pytest.mark.parametrize(('change', 'key'), [
    ({'format': 'something'}, 'format'),
    ({'units': None}, 'units'),
    ({'units': {'length': 'ft', 'mass': 'kg', 'frequency': 'Hz'}}, 'units.length'),
    ({'units': {'length': 'm', 'mass': 'lb', 'frequency': 'Hz'}}, 'units.mass'),
    ({'units': {'length': 'm', 'mass': 'kg', 'frequency': 'rad/s'}}, 'units.frequency'),
    ({'x': None}, 'x'),
    ({'y': [0.0] * 5}, 'y'),
    ({'frequencies_hz': [2.0, -8.0]}, 'frequencies_hz'),
    ({'frequencies_hz': [2.0, float('nan')]}, 'frequencies_hz'),
    ({'mode_shapes': [[0.0] * 22]}, 'mode_shapes'),
    ({'mode_shapes': [[float('nan')] * 22, [1.0] * 22]}, 'mode_shapes'),
    ({'mode_shapes': [[0.0] * 22, [1.0] * 22]}, 'mode_shapes'),
    ({'damping_ratios': [0.01, 1.5]}, 'damping_ratios'),
    ({'x': [0.0, 1.0, 2.0, 2.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0] * 2}, 'x'),
    ({'x': list(range(11)) + [0.5 + i for i in range(11)]}, 'x'),
    ({'support_x': [3.3]}, 'support_x'),
    ({'kind': ['bending']}, 'kind'),
])
def test_invalid_files_name_the_key(change, key):
    data = _valid()
    data.update(change)
    with pytest.raises(FieldError) as err:
        modes_from_mapping(data)
    assert err.value.field == key
    assert key in str(err.value)


def test_valid_minimal_mapping_and_file_errors(tmp_path):
    basis = modes_from_mapping(_valid())
    np.testing.assert_allclose(basis.frequencies_hz, [2.0, 8.0])
    np.testing.assert_allclose(basis.zeta, [0.01, 0.02])
    assert basis.kind == ('unknown', 'unknown')
    bad = tmp_path / 'bad.modes.yaml'
    bad.write_text(yaml.safe_dump({**_valid(), 'frequencies_hz': [2.0, 0.0]}))
    with pytest.raises(FieldError, match='frequencies_hz'):
        load_modes(bad)
    with pytest.raises(FieldError, match='not found'):
        load_modes(tmp_path / 'missing.yaml')
    (tmp_path / 'x.txt').write_text('x')
    with pytest.raises(FieldError, match='extension'):
        load_modes(tmp_path / 'x.txt')


@pytest.mark.parametrize('content', [bytes(range(256)) * 2, b'PK\x03\x04 truncated archive', b''])
def test_corrupt_npz_is_named_as_such(tmp_path, content):
    """Bytes that are no zip archive, or a broken one, give one FieldError on the file: not numpy's advice
    to unpickle it, and not a runtime BadZipFile."""
    bad = tmp_path / 'bad.modes.npz'
    bad.write_bytes(content)
    with pytest.raises(FieldError, match=r'bad\.modes\.npz.*(not an \.npz archive|cannot parse)') as info:
        load_modes(bad)
    assert 'pickle' not in str(info.value)
