"""Figures: every plot writes a non-empty, non-blank PNG atomically, on synthetic arrays."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib import image

from vbi_twin import plots

PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def _check_png(path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > 5_000
    pixels = image.imread(path)[..., :3]
    assert pixels.std() > 0.02                      # not a blank canvas
    assert not list(path.parent.glob('.*.tmp'))     # no temporary file left behind


@pytest.fixture
def crossing():
    """A synthetic crossing of a 10 m beam: static = -sin(πx/L) under a force at x = v t, dynamic adds
    a decaying 5 Hz oscillation; the field DAF has NaN at the supports (no static response there)."""
    t = np.linspace(0.0, 1.0, 1001)
    static = -1e-3 * np.sin(np.pi * t)
    dynamic = static * (1 + 0.1 * np.sin(2 * np.pi * 5 * t))
    x = np.linspace(0.0, 10.0, 41)
    daf = 1.05 + 0.02 * np.cos(np.pi * x / 10)
    daf[[0, -1]] = np.nan
    dac = np.sin(np.pi * x / 10)
    return t, dynamic, static, x, daf, dac


@pytest.mark.slow
def test_save_deflection(tmp_path, crossing):
    t, dynamic, static, *_ = crossing
    _check_png(plots.save_deflection(tmp_path / 'deflection.png', t, dynamic, static, 'synthetic'))


@pytest.mark.slow
def test_save_deflection_panels(tmp_path, crossing):
    t, dynamic, static, *_ = crossing
    panels = [{'t': t, 'dynamic': k * dynamic, 'static': k * static, 'title': f'panel {k}'} for k in (1, 2, 3, 4)]
    _check_png(plots.save_deflection_panels(tmp_path / 'panels.png', panels, columns=3, suptitle='four'))


def test_save_daf_vs_speed(tmp_path):
    speeds = [103.8, 334.8, 502.2, 669.6, 837.1, 1004.5]
    path = plots.save_daf_vs_speed(tmp_path / 'daf.png', speeds, {'twin': [1.25, 1.38, 1.58, 1.67, 1.65, 1.59]},
                                   {'reference': [1.246, 1.381, 1.582, 1.665, 1.651, 1.590]}, title='Tab. 3')
    _check_png(path)


@pytest.mark.slow
def test_save_daf_field_with_nan_at_supports(tmp_path, crossing):
    *_, x, daf, dac = crossing
    corrected = 1 + (daf - 1) * dac
    _check_png(plots.save_daf_field(tmp_path / 'field.png', x, daf, corrected, dac, length=10.0))


@pytest.mark.slow
def test_save_mpn_single_and_grouped(tmp_path):
    shares = np.array([0.87, 0.09, 0.02, 0.0, 0.007, 0.003, 0.0, 0.001])
    _check_png(plots.save_mpn(tmp_path / 'mpn.png', shares, [0, 1, 2, 4], np.arange(1, 9) * 4.5,
                              ['bending'] * 8))
    _check_png(plots.save_mpn(tmp_path / 'mpn2.png', {'MPS': shares, 'MPN': shares[::-1]}, [0]))
    many = np.full(50, 0.02)
    _check_png(plots.save_mpn(tmp_path / 'mpn50.png', many, range(10)))


@pytest.mark.slow
def test_save_crossing_overwrites_atomically(tmp_path, crossing):
    t, dynamic, static, x, daf, dac = crossing
    target = tmp_path / 'out' / 'crossing.png'
    plots.save_crossing(target, t, dynamic, static, x, daf, daf, dac, 10.0, 'first')
    first = target.read_bytes()
    plots.save_crossing(target, t, 2 * dynamic, static, x, daf, daf, None, None, 'second')
    assert target.read_bytes() != first
    _check_png(target)


def test_length_unit_reads_sensibly():
    assert plots._length_unit(0.5) == (1.0, 'm')
    assert plots._length_unit(1e-3) == (1e3, 'mm')
    assert plots._length_unit(1e-6) == (1e6, 'µm')
