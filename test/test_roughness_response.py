"""Road roughness (ISO 8608) and response post-processing (peaks, DAF, MPS/MPN, DAC)."""

import numpy as np
import pytest

from vbi_twin.model import vehicles as vm
from vbi_twin.model.beam import Section, build_beam
from vbi_twin.model.coupling import Traffic, simulate
from vbi_twin.model.influence import static_influence_lines
from vbi_twin.model.kinematics import crossing_duration, entering_path
from vbi_twin.model.modes import modal_analysis
from vbi_twin.model.response import (
    ModalStaticFlexibility,
    corrected_daf,
    dac,
    displacement_amplitude,
    modal_participation,
    point_response,
    refined_peak_abs,
    select_modes,
)
from vbi_twin.model.roughness import ISO8608_GD, iso8608_harmonics, iso8608_profile


def test_iso_classes_scale_by_factor_four_in_psd():
    # same seed ⇒ same phases; each class step multiplies Gd by 4, the elevation by exactly 2
    a = iso8608_profile("A", 0, 200, seed=7)
    c = iso8608_profile("C", 0, 200, seed=7)
    x = np.linspace(0, 200, 5001)
    assert np.allclose(c.elevation(x), 4 * a.elevation(x), rtol=1e-12, atol=1e-15)


def test_fft_synthesis_equals_the_harmonic_sum():
    """The profile is the ISO harmonic sum Σ A cos(2π n x + φ): exactly (round-off) at the grid knots of the
    FFT synthesis, and within the cubic-spline error between them (20 knots per shortest wavelength:
    ≤ (2π/20)⁴/384 ≈ 2.5e-5 of the amplitude)."""
    prof = iso8608_profile("B", -3.0, 40.0, seed=9, tracks_y=(-1.0, 1.0), n_min=0.05, n_max=5.0, n_harmonics=400)
    n, amp, phases = iso8608_harmonics("B", 9, 2, 0.05, 5.0, 400)
    knots = prof.tracks[0].x[::7]
    x = np.random.default_rng(0).uniform(-3.0, 40.0, 300)
    for phase, y in zip(phases, (-1.0, 1.0), strict=True):
        def direct(pts, phase=phase):
            return (amp * np.cos(2 * np.pi * n * pts[:, None] + phase)).sum(axis=1)
        sigma = np.std(direct(x))
        assert np.allclose(prof.elevation(knots, y), direct(knots), rtol=0, atol=1e-12 * sigma * n.size)
        assert np.allclose(prof.elevation(x, y), direct(x), rtol=0, atol=2.5e-5 * amp.sum())


def test_iso_profile_variance_matches_psd_integral():
    # σ² = ∫ Gd(n0)(n/n0)^-2 dn over [n_min, n_max] = Gd(n0) n0² (1/n_min − 1/n_max)
    n_min, n_max = 0.05, 2.83
    prof = iso8608_profile("D", 0, 1000, seed=3, n_min=n_min, n_max=n_max, n_harmonics=500)
    x = np.linspace(0, 1000, 200_001)
    var = np.var(prof.elevation(x))
    expected = ISO8608_GD["D"] * 0.1**2 * (1 / n_min - 1 / n_max)
    assert var == pytest.approx(expected, rel=0.08)  # finite-length sampling of random phases


def test_tracks_are_independent_and_slope_is_derivative():
    p = iso8608_profile("C", 0, 100, seed=1, tracks_y=(-1.0, 1.0))
    x = np.linspace(1, 99, 2000)
    left, right = p.elevation(x, 1.0), p.elevation(x, -1.0)
    assert abs(np.corrcoef(left, right)[0, 1]) < 0.3
    h = 1e-5
    fd = (p.elevation(x + h, 1.0) - p.elevation(x - h, 1.0)) / (2 * h)
    assert np.allclose(p.slope(x, 1.0), fd, rtol=1e-5, atol=1e-9)


def test_bad_road_class():
    with pytest.raises(ValueError, match="road.class"):
        iso8608_profile("Z", 0, 10, seed=1)


def test_refined_peak_recovers_sine_peak_from_coarse_samples():
    t = np.linspace(0, 1, 11)  # 10 samples per period, peak between samples
    w, wd = np.sin(2 * np.pi * t), 2 * np.pi * np.cos(2 * np.pi * t)  # peak at t = 0.25
    assert np.max(np.abs(w)) < 0.96
    assert refined_peak_abs(t, w, wd) == pytest.approx(1.0, abs=2e-3)


@pytest.fixture(scope="module")
def crossing():
    L = 30.0
    beam = build_beam([L], 30, Section.from_poisson(3e10, 0.2, 3.0, 1.5, 2.0, 2500.0, 8.0), ["pinned", "pinned"])
    basis = modal_analysis(beam, 15)
    veh = vm.moving_forces([2e5])
    path = entering_path(veh.contact_x, 25.0)
    res = simulate(basis, Traffic((veh,), (path,)), 2e-3, crossing_duration(path, veh.contact_x, L))
    return beam, basis, res, L


def test_modal_static_flexibility_converges_to_fe(crossing):
    beam, basis, _, L = crossing
    fe = static_influence_lines(beam, [L / 2]).at(np.linspace(0, L, 31))
    modal = ModalStaticFlexibility(basis, np.array([L / 2]), np.array([0.0])).at(np.linspace(0, L, 31))
    assert np.allclose(modal, fe, rtol=0, atol=2e-3 * np.abs(fe).max())


def test_participation_shares_and_selection(crossing):
    _, basis, res, _ = crossing
    part = modal_participation(res.xi, basis.shapes.node_values())
    assert part.mps.sum() == pytest.approx(1.0) and part.mpn.sum() == pytest.approx(1.0)
    assert np.argmax(part.mps) == 0 and part.mps[0] > 0.8
    sel = select_modes(part.mps, 0.995)
    assert 0 in sel and part.mps[sel].sum() >= 0.995
    # fewest: dropping the smallest selected mode falls below the threshold
    assert part.mps[sel].sum() - part.mps[sel].min() < 0.995


def test_dac_and_corrected_daf_at_reference(crossing):
    beam, basis, res, L = crossing
    nodes = basis.shapes.node_x
    part = modal_participation(res.xi, basis.shapes.node_values())
    da = displacement_amplitude(part.mpn_field, basis.modal_mass, basis.omega, [2 * np.pi * 3.0], basis.zeta)
    mid = int(np.argmin(np.abs(nodes - L / 2)))
    d = dac(da, mid)
    assert d[mid] == pytest.approx(1.0) and np.all(d[[0, -1]] < 1e-6)
    pr = point_response(res, static_influence_lines(beam, nodes[1:-1]), nodes[1:-1])
    cd = corrected_daf(pr.daf, d[1:-1])
    assert cd[mid - 1] == pytest.approx(pr.daf[mid - 1])
    assert np.all(np.abs(cd - 1) <= np.abs(pr.daf - 1) * np.max(d) + 1e-12)


def test_truncation_correction_matches_the_full_basis(crossing):
    """With a single retained mode the plain modal peak misses the static share of the omitted modes
    (1 − 96/π⁴ ≈ 1.45 % at midspan of an SS beam); the mode-acceleration correction restores it, so the
    1-mode DAF agrees with the 15-mode DAF at a slow crossing (α ≈ 0.02)."""
    beam, basis, _, L = crossing
    veh = vm.moving_forces([2e5])
    v = 0.02 * basis.omega[0] * L / np.pi
    path = entering_path(veh.contact_x, v)
    dur = crossing_duration(path, veh.contact_x, L)
    flex = static_influence_lines(beam, [L / 2])
    full = point_response(simulate(basis, Traffic((veh,), (path,)), 5e-3, dur), flex, [L / 2]).daf[0]
    res1 = simulate(basis.select([0]), Traffic((veh,), (path,)), 5e-3, dur)
    plain = point_response(res1, flex, [L / 2], static_correction=False).daf[0]
    corrected = point_response(res1, flex, [L / 2]).daf[0]
    assert abs(plain / full - 1) > 0.01
    assert abs(corrected / full - 1) < 2e-3
