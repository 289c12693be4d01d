"""Built-in FE beam and modal analysis against closed forms (vbi_twin.model.beam / modes)."""

import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from vbi_twin.errors import FieldError
from vbi_twin.model.beam import (
    PointMass,
    Section,
    Support,
    build_beam,
    shear_modulus,
)
from vbi_twin.model.influence import static_influence_lines
from vbi_twin.model.modes import (
    BeamModeShapes,
    Damping,
    ModalBasis,
    ModeShapes,
    modal_analysis,
    rayleigh_coefficients,
)

SEC = Section(E=2.1e11, G=8.1e10, A=0.01, I=2.0e-5, J=1.0e-5, rho=7850.0, width=1.2)
EI = SEC.E * SEC.I
MASS = SEC.rho * SEC.A  # kg/m
L = 10.0

# Clamped–clamped βL roots of cos βL cosh βL = 1 (Blevins, Formulas for natural frequency, Tab. 8-1)
BETA_L_CC = np.array([4.730040744862704, 7.853204624095838, 10.995607838001671, 14.137165491257464])
# Clamped–pinned root, tan βL = tanh βL: the antisymmetric mode of two equal continuous spans (Blevins)
BETA_L_CP1 = 3.926602312047919


def omega_from_beta_l(beta_l, span):
    """Euler–Bernoulli circular frequency (rad/s) from βL."""
    return (np.asarray(beta_l) / span) ** 2 * np.sqrt(EI / MASS)


def ss_omega(n, span=L):
    """Simply supported beam: ω_n = (nπ/L)² sqrt(EI/m)."""
    return omega_from_beta_l(np.asarray(n) * np.pi, span)


def bending(basis):
    return basis.omega[[k == 'bending' for k in basis.kind]]


def reduced_unity(beam, basis):
    """Unity-scaled modes as reduced DOF vectors (n_dof, m), from the nodal arrays of the shapes."""
    nodal = basis.shapes.nodal.reshape(-1, basis.n_modes)
    flat = beam.dof_map.ravel()
    phi = np.zeros((beam.n_dof, basis.n_modes))
    phi[flat[flat >= 0]] = nodal[flat >= 0]
    return phi


# ------------------------------------------------------------------------------------------ frequencies

def test_simply_supported_bending_frequencies_and_mesh_convergence():
    errors = []
    for n_el in (10, 20, 40):
        beam = build_beam([L], n_el, SEC, ['pinned', 'roller'], torsion=False)
        basis = modal_analysis(beam, 4)
        errors.append(basis.omega / ss_omega([1, 2, 3, 4]) - 1.0)
    errors = np.array(errors)
    assert np.all(errors > -1e-9)  # consistent-mass Hermite elements bound the frequencies from above
    assert np.all(np.abs(errors[-1]) < 1e-5)
    # Hermite cubics converge as h⁴ in frequency: halving h divides the error by ≈ 16
    ratio = errors[0] / errors[1]
    assert np.all((ratio > 13) & (ratio < 19)), ratio


def test_clamped_clamped_bending_frequencies():
    beam = build_beam([L], 60, SEC, ['clamped', 'clamped'], torsion=False)
    basis = modal_analysis(beam, 4)
    np.testing.assert_allclose(basis.omega, omega_from_beta_l(BETA_L_CC, L), rtol=5e-6)
    coarse = modal_analysis(build_beam([L], 15, SEC, ['clamped', 'clamped'], torsion=False), 4)
    err_c = coarse.omega / omega_from_beta_l(BETA_L_CC, L) - 1
    err_f = basis.omega / omega_from_beta_l(BETA_L_CC, L) - 1
    assert np.all(np.abs(err_f) < np.abs(err_c) / 50)  # (60/15)⁴ = 256 in theory


@pytest.mark.slow
def test_two_span_continuous_frequencies():
    # equal spans: mode 1 = simply supported span (antisymmetric), mode 2 = clamped–pinned span
    beam = build_beam([L, L], 40, SEC, ['pinned', 'pinned', 'roller'], torsion=False)
    basis = modal_analysis(beam, 2)
    np.testing.assert_allclose(basis.omega[0], ss_omega(1), rtol=1e-6)
    np.testing.assert_allclose(basis.omega[1], omega_from_beta_l(BETA_L_CP1, L), rtol=1e-6)


@pytest.mark.slow
def test_torsion_frequencies_simply_supported_fork():
    # St Venant torsion, fork supports: ω_n = (nπ/L) sqrt(GJ/(ρ I_polar)) (continuum);
    # linear consistent-mass elements give exactly ω_h² = (6c²/h²)(1 − cos kh)/(2 + cos kh), k = nπ/L
    n_el = 200
    beam = build_beam([L], n_el, SEC, ['pinned', 'roller'])
    basis = modal_analysis(beam, 12)
    om_t = basis.omega[[k == 'torsion' for k in basis.kind]][:3]
    c = np.sqrt(SEC.G * SEC.J / (SEC.rho * SEC.polar_moment))
    k = np.arange(1, 4) * np.pi / L
    h = L / n_el
    discrete = np.sqrt(6 * c**2 / h**2 * (1 - np.cos(k * h)) / (2 + np.cos(k * h)))
    np.testing.assert_allclose(om_t, discrete, rtol=1e-9)
    np.testing.assert_allclose(om_t, k * c, rtol=1e-4)
    np.testing.assert_allclose(bending(basis)[:3], ss_omega([1, 2, 3]), rtol=1e-6)


def _rot_spring_det(beta_l, kappa):
    """Frequency determinant of an Euler beam, w = 0 at both ends, EI w'' = ±k w' (κ = kL/EI).

    w = A sin βx + B cos βx + C sinh βx + D cosh βx, in units of L (x ∈ [0, 1]):
    w(0) = 0, w''(0) − κ w'(0) = 0, w(1) = 0, w''(1) + κ w'(1) = 0."""
    b = beta_l
    s, c, sh, ch = np.sin(b), np.cos(b), np.sinh(b), np.cosh(b)
    rows = np.array([
        [0.0, 1.0, 0.0, 1.0],
        [-kappa * b, -b**2, -kappa * b, b**2],
        [s, c, sh, ch],
        [-b**2 * s + kappa * b * c, -b**2 * c - kappa * b * s, b**2 * sh + kappa * b * ch,
         b**2 * ch + kappa * b * sh],
    ])
    return np.linalg.det(rows) / ch


def rot_spring_beta_l(kappa, n_roots):
    grid = np.linspace(0.5, 16.0, 3000)
    vals = np.array([_rot_spring_det(g, kappa) for g in grid])
    roots = [brentq(_rot_spring_det, grid[i], grid[i + 1], args=(kappa,), xtol=1e-14)
             for i in np.flatnonzero(np.sign(vals[:-1]) != np.sign(vals[1:]))]
    return np.array(roots[:n_roots])


@pytest.mark.slow
@pytest.mark.parametrize('kappa', [1.0, 10.0, 100.0])
def test_rotational_spring_supports_vs_transcendental_equation(kappa):
    k_rot = kappa * EI / L
    beam = build_beam([L], 60, SEC, [Support(0.0, 'rotational_spring', k_rot=k_rot),
                                     Support(L, 'rotational_spring', k_rot=k_rot)], torsion=False)
    basis = modal_analysis(beam, 3)
    beta = rot_spring_beta_l(kappa, 3)
    assert np.all((beta > np.pi * np.arange(1, 4)) & (beta < BETA_L_CC[:3]))
    np.testing.assert_allclose(basis.omega, omega_from_beta_l(beta, L), rtol=5e-6)


@pytest.mark.slow
def test_rotational_spring_limits_pinned_and_clamped():
    soft = build_beam([L], 40, SEC, [Support(0, 'rotational_spring', k_rot=0.0),
                                     Support(L, 'rotational_spring', k_rot=0.0)], torsion=False)
    pinned = build_beam([L], 40, SEC, ['pinned', 'roller'], torsion=False)
    np.testing.assert_allclose(modal_analysis(soft, 3).omega, modal_analysis(pinned, 3).omega, rtol=1e-12)
    k_big = 1e9 * EI / L
    stiff = build_beam([L], 40, SEC, [Support(0, 'rotational_spring', k_rot=k_big),
                                      Support(L, 'rotational_spring', k_rot=k_big)], torsion=False)
    clamped = build_beam([L], 40, SEC, ['clamped', 'clamped'], torsion=False)
    np.testing.assert_allclose(modal_analysis(stiff, 3).omega, modal_analysis(clamped, 3).omega, rtol=1e-7)


def test_vertical_springs_stiff_limit_is_pinned():
    k = 1e6 * EI / L**3 * 1e6
    sprung = build_beam([L], 30, SEC, [Support(0, 'vertical_spring', k_vert=k),
                                       Support(L, 'vertical_spring', k_vert=k)], torsion=False)
    pinned = build_beam([L], 30, SEC, ['pinned', 'roller'], torsion=False)
    np.testing.assert_allclose(modal_analysis(sprung, 3).omega, modal_analysis(pinned, 3).omega, rtol=1e-8)


def _vert_spring_det(beta_l, kappa):
    """Frequency determinant of an Euler beam on end springs k, free rotation (κ = kL³/EI), x in units of L.

    w''(0) = 0, w'''(0) + κ w(0) = 0, w''(1) = 0, w'''(1) − κ w(1) = 0: the natural conditions of
    δ[½∫EI w''² dx + ½k w(0)² + ½k w(L)²] = 0."""
    b = beta_l
    s, c, sh, ch = np.sin(b), np.cos(b), np.sinh(b), np.cosh(b)
    rows = np.array([
        [0.0, -1.0, 0.0, 1.0],
        [-b**3, kappa, b**3, kappa],
        [-s, -c, sh, ch],
        [-b**3 * c - kappa * s, b**3 * s - kappa * c, b**3 * ch - kappa * sh, b**3 * sh - kappa * ch],
    ])
    return np.linalg.det(rows) / ch


@pytest.mark.slow
@pytest.mark.parametrize('kappa', [10.0, 1000.0])
def test_vertical_spring_supports_vs_transcendental_equation(kappa):
    k = kappa * EI / L**3
    beam = build_beam([L], 60, SEC, [Support(0, 'vertical_spring', k_vert=k),
                                     Support(L, 'vertical_spring', k_vert=k)], torsion=False)
    basis = modal_analysis(beam, 3)
    grid = np.linspace(0.3, 12.0, 4000)
    vals = np.array([_vert_spring_det(g, kappa) for g in grid])
    beta = np.array([brentq(_vert_spring_det, grid[i], grid[i + 1], args=(kappa,), xtol=1e-14)
                     for i in np.flatnonzero(np.sign(vals[:-1]) != np.sign(vals[1:]))])[:3]
    # the two lowest are bounce and pitch, below their rigid-bar values (βL)⁴ = 2κ and 6κ
    assert beta[0] ** 4 < 2 * kappa and beta[1] ** 4 < 6 * kappa
    np.testing.assert_allclose(basis.omega, omega_from_beta_l(beta, L), rtol=5e-6)


@pytest.mark.parametrize('solver', ['dense', 'sparse'])
def test_free_beam_is_a_mechanism_for_either_solver(solver):
    """Springs of 1e-12 N/m: the rigid-body modes come out at ω² ≤ round-off, whether or not the LAPACK's
    factorisation noticed the singular stiffness; a LinAlgError says so (the builder names bridge.supports).
    Soft but real springs (κ = 1e-6: bounce at ω² = 2k/(mL), far above round-off) are not a mechanism."""
    free = build_beam([L], 30, SEC, [Support(0, 'vertical_spring', k_vert=1e-12),
                                     Support(L, 'vertical_spring', k_vert=1e-12)], torsion=False)
    with pytest.raises(np.linalg.LinAlgError):       # LAPACK's own (dense, here) or the ω² check's
        modal_analysis(free, 3, solver=solver)
    k = 1e-6 * EI / L**3
    soft = build_beam([L], 30, SEC, [Support(0, 'vertical_spring', k_vert=k),
                                     Support(L, 'vertical_spring', k_vert=k)], torsion=False)
    assert modal_analysis(soft, 3, solver=solver).omega[0] ** 2 == pytest.approx(2 * k / (MASS * L), rel=1e-3)


def test_fine_mesh_is_not_a_mechanism():
    """4000 elements per span: the lowest ω² is 9e-16 of the stiffness scale K_ii/M_ii (round-off warned
    about), still above the mechanism threshold (ε), and the frequency is right to the warned round-off."""
    beam = build_beam([L], 4000, SEC, ['pinned', 'roller'], torsion=False)
    with pytest.warns(RuntimeWarning, match='round-off'):
        basis = modal_analysis(beam, 1)
    assert basis.omega[0] == pytest.approx(ss_omega(1), rel=1e-2)


def test_mass_and_stiffness_scaling_laws():
    # ω ∝ sqrt(E) and ω ∝ 1/sqrt(mass per length) for a uniform beam
    base = modal_analysis(build_beam([L], 20, SEC, ['pinned', 'roller'], torsion=False), 3).omega
    stiff = modal_analysis(build_beam([L], 20, SEC, ['pinned', 'roller'], torsion=False, e_scale=1.21), 3)
    np.testing.assert_allclose(stiff.omega, base * 1.1, rtol=1e-10)
    heavy = modal_analysis(build_beam([L], 20, SEC, ['pinned', 'roller'], torsion=False,
                                      added_mass=3 * MASS), 3)
    np.testing.assert_allclose(heavy.omega, base / 2.0, rtol=1e-10)


def test_total_mass_with_point_masses_is_conserved():
    # on vertical springs every w is free: rigid translation e gives eᵀMe = total mass
    beam = build_beam([4.0, 6.0], [8, 12], SEC, [Support(0, 'vertical_spring', k_vert=1e7),
                                                 Support(4, 'vertical_spring', k_vert=1e7),
                                                 Support(10, 'vertical_spring', k_vert=1e7)],
                      point_masses=[PointMass(2.7, 50.0, 0.3), (7.31, 20.0)], added_mass=12.0)
    e = np.zeros(beam.n_dof)
    e[beam.dof_map[:, 0]] = 1.0
    np.testing.assert_allclose(e @ (beam.M @ e), (MASS + 12.0) * 10.0 + 70.0, rtol=1e-12)


def test_point_mass_at_midspan_lowers_symmetric_mode_only():
    # a point mass at midspan leaves the antisymmetric mode 2 (node at midspan) unchanged
    plain = modal_analysis(build_beam([L], 20, SEC, ['pinned', 'roller'], torsion=False), 2).omega
    loaded = modal_analysis(build_beam([L], 20, SEC, ['pinned', 'roller'], torsion=False,
                                       point_masses=[(L / 2, 0.3 * MASS * L)]), 2).omega
    assert loaded[0] < 0.9 * plain[0]
    np.testing.assert_allclose(loaded[1], plain[1], rtol=1e-10)


@pytest.mark.slow
def test_dense_and_sparse_solvers_agree():
    beam = build_beam([20, 30, 20], [30, 45, 30], SEC, ['pinned'] * 3 + ['roller'])
    dense = modal_analysis(beam, 15, solver='dense')
    sparse = modal_analysis(beam, 15, solver='sparse')
    np.testing.assert_allclose(sparse.omega, dense.omega, rtol=1e-9)
    np.testing.assert_allclose(sparse.dmx, dense.dmx, rtol=1e-6)
    x = np.linspace(0, 70, 301)
    np.testing.assert_allclose(sparse.shapes.values(x, 0.4), dense.shapes.values(x, 0.4), atol=1e-6)


@pytest.mark.slow
def test_large_model_sparse_solution():
    # 10 equal continuous 40 m spans, ≥ 10⁴ DOFs: ω₁ is the simply supported span value (adjacent spans
    # alternate). Tolerance: round-off in K grows as (elements per span)⁴, ~1e-7 here, not discretisation.
    beam = build_beam([40.0] * 10, 334, SEC, ['pinned'] * 10 + ['roller'])
    assert beam.n_dof >= 10_000
    t0 = time.perf_counter()
    basis = modal_analysis(beam, 30)
    elapsed = time.perf_counter() - t0
    np.testing.assert_allclose(basis.omega[0], ss_omega(1, 40.0), rtol=1e-6)
    # the ten "one half-wave per span" modes fill the band between the pinned–pinned and the
    # clamped–clamped span values (βL = π … 4.7300); the eleventh lies above it
    band = bending(basis)
    assert np.all((band[:10] >= ss_omega(1, 40.0) * (1 - 1e-6)) & (band[:10] < omega_from_beta_l(BETA_L_CC[0], 40.0)))
    assert band[10] > omega_from_beta_l(BETA_L_CC[0], 40.0)
    assert np.all(np.diff(basis.omega) >= 0)
    assert elapsed < 30.0


# ------------------------------------------------------------------------------------------ scaling

@pytest.mark.slow
def test_unity_scaling_and_m_orthogonality():
    beam = build_beam([20, 30, 20], [20, 30, 20], SEC, ['pinned', 'pinned', 'pinned', 'roller'])
    basis = modal_analysis(beam, 12)
    assert {'bending', 'torsion'} <= set(basis.kind)
    b2 = SEC.width / 2
    grid = np.stack([basis.shapes.node_values(y) for y in (-b2, 0.0, b2)])
    np.testing.assert_allclose(np.abs(grid).max(axis=(0, 1)), 1.0, rtol=1e-14)
    # sign convention: the first ordinate along x (right edge, centre, left edge) with |.| >= 0.55 is > 0
    ordered = np.transpose(grid, (1, 0, 2)).reshape(-1, basis.n_modes)
    first = np.argmax(np.abs(ordered) >= 0.55, axis=0)
    assert np.all(ordered[first, np.arange(basis.n_modes)] > 0)
    phi = reduced_unity(beam, basis)
    modal_m = phi.T @ (beam.M @ phi)
    modal_k = phi.T @ (beam.K @ phi)
    np.testing.assert_allclose(np.diag(modal_m), basis.modal_mass, rtol=1e-10)
    np.testing.assert_allclose(np.diag(modal_m), 1 / basis.dmx**2, rtol=1e-10)
    off = modal_m - np.diag(np.diag(modal_m))
    assert np.abs(off).max() < 1e-9 * basis.modal_mass.max()
    np.testing.assert_allclose(np.diag(modal_k), basis.omega**2 * basis.modal_mass, rtol=1e-9)


def test_ss_beam_modal_mass_is_half_the_beam_mass():
    # unity-scaled sin(nπx/L): modal mass = m L / 2 (Euler beam, bending). The FE error of the peak
    # ordinate grows as (n h)⁴: 3e-8·n⁴ at 60 elements; a coarser mesh (30) must be ≈ 16× worse.
    n = np.arange(1, 4)
    fine = modal_analysis(build_beam([L], 60, SEC, ['pinned', 'roller'], torsion=False), 3)
    rel = np.abs(fine.modal_mass / (MASS * L / 2) - 1)
    assert np.all(rel < 3e-8 * n**4), rel
    coarse = modal_analysis(build_beam([L], 30, SEC, ['pinned', 'roller'], torsion=False), 3)
    ratio = (np.abs(coarse.modal_mass / (MASS * L / 2) - 1) / rel)[[0, 2]]  # peaks L/2, L/6 on nodes of both
    assert np.all((ratio > 12) & (ratio < 20)), ratio


# ------------------------------------------------------------------------------------------ damping

def test_rayleigh_damping_reproduces_the_two_target_ratios():
    beam = build_beam([L], 30, SEC, ['pinned', 'roller'])
    basis = modal_analysis(beam, 8, Damping.rayleigh(0.02, 0.05, modes=(0, 1), mode_kind='bending'))
    ib = [i for i, k in enumerate(basis.kind) if k == 'bending']
    np.testing.assert_allclose(basis.zeta[ib[:2]], [0.02, 0.05], rtol=1e-12)
    alpha, beta = rayleigh_coefficients(basis.omega[ib[0]], basis.omega[ib[1]], 0.02, 0.05)
    assert rayleigh_coefficients(basis.omega[ib[:2]], (0.02, 0.05)) == (alpha, beta)
    # closed form: α = 2ω_iω_j(ζ_iω_j − ζ_jω_i)/(ω_j² − ω_i²), β = 2(ζ_jω_j − ζ_iω_i)/(ω_j² − ω_i²)
    wi, wj = basis.omega[ib[0]], basis.omega[ib[1]]
    np.testing.assert_allclose(alpha, 2 * wi * wj * (0.02 * wj - 0.05 * wi) / (wj**2 - wi**2), rtol=1e-12)
    np.testing.assert_allclose(beta, 2 * (0.05 * wj - 0.02 * wi) / (wj**2 - wi**2), rtol=1e-12)
    np.testing.assert_allclose(basis.zeta, alpha / (2 * basis.omega) + beta * basis.omega / 2, rtol=1e-12)
    # C = αM + βK is diagonalised by the modes with 2ζω
    phi = reduced_unity(beam, basis)
    C = alpha * beam.M + beta * beam.K
    np.testing.assert_allclose(np.diag(phi.T @ (C @ phi)) / basis.modal_mass,
                               2 * basis.zeta * basis.omega, rtol=1e-8)


def test_per_mode_and_constant_damping():
    beam = build_beam([L], 10, SEC, ['pinned', 'roller'], torsion=False)
    assert np.all(modal_analysis(beam, 3).zeta == 0)
    np.testing.assert_array_equal(modal_analysis(beam, 3, 0.03).zeta, [0.03] * 3)
    np.testing.assert_array_equal(modal_analysis(beam, 3, [0.01, 0.02, 0.04]).zeta, [0.01, 0.02, 0.04])
    with pytest.raises(ValueError, match='damping.ratios'):
        modal_analysis(beam, 3, [0.01, 0.02])
    with pytest.raises(ValueError, match='damping.ratios'):
        modal_analysis(beam, 3, -0.1)


# ------------------------------------------------------------------------------------------ shapes

def test_mode_shapes_interpolation_sin_and_slopes():
    beam = build_beam([L], 40, SEC, ['pinned', 'roller'], torsion=False)
    basis = modal_analysis(beam, 3)
    shapes = basis.shapes
    assert isinstance(shapes, ModeShapes) and isinstance(shapes, BeamModeShapes)
    rng = np.random.default_rng(3)
    x = rng.uniform(0, L, 2000)
    n = np.arange(1, 4)
    exact = np.sin(np.outer(x, n) * np.pi / L)
    np.testing.assert_allclose(shapes.values(x, 0.0), exact, atol=2e-5)
    np.testing.assert_allclose(shapes.slopes(x, 0.0), np.cos(np.outer(x, n) * np.pi / L) * n * np.pi / L,
                               atol=2e-3 * np.pi / L * 3)
    # slopes are the x-derivative of values (central difference)
    h = 1e-5
    xi = rng.uniform(0.1, L - 0.1, 50)
    fd = (shapes.values(xi + h, 0.3) - shapes.values(xi - h, 0.3)) / (2 * h)
    np.testing.assert_allclose(shapes.slopes(xi, 0.3), fd, atol=1e-7)
    # off the deck: zero; on_deck flags
    off = np.array([-1.0, -1e-9, L + 1e-9, 25.0])
    assert not shapes.on_deck(off).any()
    assert np.all(shapes.values(off) == 0) and np.all(shapes.slopes(off) == 0)
    assert shapes.on_deck(np.array([0.0, L])).all()
    np.testing.assert_allclose(shapes.values(beam.node_x), shapes.node_values(), atol=1e-15)


@pytest.mark.slow
def test_torsion_offsets_and_select():
    beam = build_beam([20, 30, 20], 20, SEC, ['pinned', 'pinned', 'pinned', 'roller'])
    basis = modal_analysis(beam, 12)
    rng = np.random.default_rng(5)
    x = rng.uniform(0, 70, 500)
    y = rng.uniform(-0.6, 0.6, 500)
    v0 = basis.shapes.values(x, 0.0)
    v1 = basis.shapes.values(x, 1.0)
    np.testing.assert_allclose(basis.shapes.values(x, y), v0 + y[:, None] * (v1 - v0), atol=1e-12)
    it = [i for i, k in enumerate(basis.kind) if k == 'torsion']
    ib = [i for i, k in enumerate(basis.kind) if k == 'bending']
    np.testing.assert_allclose(v1[:, ib], v0[:, ib], atol=1e-9)       # bending: no twist
    np.testing.assert_allclose(v0[:, it], 0.0, atol=1e-9)             # torsion: centreline still
    sub = basis.select([it[0], ib[1]])
    assert isinstance(sub, ModalBasis) and sub.kind == ('torsion', 'bending')
    np.testing.assert_array_equal(sub.omega, basis.omega[[it[0], ib[1]]])
    np.testing.assert_array_equal(sub.shapes.values(x, y), basis.shapes.values(x, y)[:, [it[0], ib[1]]])
    np.testing.assert_allclose(sub.frequencies_hz, sub.omega / (2 * np.pi))


@pytest.mark.timing
def test_shape_evaluation_is_vectorised_and_fast():
    # 30 shapes and slopes at 10⁵ points cost no more than twice numpy's sin and cos of as many values (measured
    # 0.1-0.25 of it under load, interleaved); a loop over the points in Python would be about 100 times slower
    beam = build_beam([20, 30, 20], 200, SEC, ['pinned', 'pinned', 'pinned', 'roller'])
    basis = modal_analysis(beam, 30)
    x = np.linspace(-5, 75, 100_000)
    v = basis.shapes.values(x, 0.5)
    s = basis.shapes.slopes(x, 0.5)
    assert v.shape == s.shape == (100_000, 30)
    wavenumbers = np.arange(1, 31) * np.pi / 70.0
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'bench'))
    from timing import best_of  # the benchmarks' best-of-N
    shapes = best_of(lambda: (basis.shapes.values(x, 0.5), basis.shapes.slopes(x, 0.5)), 5)
    closed_form = best_of(lambda: (np.sin(np.outer(x, wavenumbers)), np.cos(np.outer(x, wavenumbers))), 5)
    assert shapes < 2.0 * closed_form, (shapes, closed_form)


# ------------------------------------------------------------------------------------------ static

def ss_deflection(P, a, x, span):
    """Downward deflection of an SS beam under downward P at a (Roark/Gere: P b x (L² − b² − x²)/(6EIL))."""
    a, x = np.meshgrid(a, x, indexing='ij')
    lo = np.minimum(a, x)
    hi = np.maximum(a, x)
    return P * lo * (span - hi) * (span**2 - lo**2 - (span - hi) ** 2) / (6 * EI * span)


def test_static_influence_simply_supported_closed_form():
    beam = build_beam([L], 10, SEC, ['pinned', 'roller'])
    a = np.array([0.0, 0.4, 2.5, 5.0, 6.2, 9.9, L])
    # outputs on nodes: the Hermite solution is exact for every load position (unloaded elements carry
    # exact cubics), so the coarse mesh matches the closed form to round-off
    nodes = np.array([2.0, 5.0, 8.0])
    on_nodes = static_influence_lines(beam, nodes)
    np.testing.assert_allclose(on_nodes.at(a), ss_deflection(1.0, a, nodes, L), rtol=1e-10, atol=1e-18)
    sym = on_nodes.at(nodes)
    np.testing.assert_allclose(sym, sym.T, rtol=1e-12)  # Maxwell reciprocity
    # outputs between nodes: the load-and-output element is interpolated; converges with the mesh
    x_out = np.array([1.3, 5.0, 7.77])
    fine = static_influence_lines(build_beam([L], 200, SEC, ['pinned', 'roller']), x_out, 0.0)
    np.testing.assert_allclose(fine.at(a, 0.0), ss_deflection(1.0, a, x_out, L), rtol=1e-6, atol=1e-15)
    coarse = static_influence_lines(beam, x_out, 0.0)
    assert np.all(coarse.at(np.array([-1.0, L + 0.5])) == 0.0)  # off the deck
    assert np.all(coarse.at(a) >= 0)  # upward unit force → upward displacement


def test_static_influence_two_span_continuous_closed_form():
    # superposition on the 2L SS beam with the redundant middle reaction R (textbook force method)
    span = 2 * L
    beam = build_beam([L, L], 20, SEC, ['pinned', 'pinned', 'roller'])
    x_out = np.array([3.0, 10.0, 14.5])
    a = np.array([2.0, 5.0, 13.0, 17.5])
    got = static_influence_lines(beam, x_out).at(a)
    d = ss_deflection
    R = d(1.0, a, [L], span)[:, 0] / d(1.0, [L], [L], span)[0, 0]
    expect = d(1.0, a, x_out, span) - R[:, None] * d(1.0, [L], x_out, span)
    np.testing.assert_allclose(got, expect, rtol=1e-9, atol=1e-16)
    np.testing.assert_allclose(got[:, 1], 0.0, atol=1e-16)  # no displacement over the middle support


def test_static_influence_eccentric_load_twists_the_deck():
    # fork supports: torque T = y·P at a gives θ(x) = T x (L − a)/(GJ L) for x ≤ a
    beam = build_beam([L], 10, SEC, ['pinned', 'roller'])
    a, y, x, y_out = 6.0, 0.5, 4.0, -0.6
    got = static_influence_lines(beam, [x], y_out).at([a], y)[0, 0]
    theta = y * x * (L - a) / (SEC.G * SEC.J * L)
    np.testing.assert_allclose(got, ss_deflection(1.0, [a], [x], L)[0, 0] + y_out * theta, rtol=1e-10)


# ------------------------------------------------------------------------------------------ input

@pytest.mark.parametrize(('kwargs', 'field'), [
    ({'spans': [10.0, -2.0]}, 'spans[1]'),
    ({'spans': []}, 'spans'),
    ({'elements_per_span': 0}, 'elements_per_span[0]'),
    ({'elements_per_span': [4, 4]}, 'elements_per_span'),
    ({'supports': ['pinned']}, 'supports'),
    ({'supports': ['pinned', 'hinge']}, 'supports[1].kind'),
    ({'supports': ['pinned', Support(9.0, 'roller')]}, 'supports[1].x'),
    ({'supports': ['pinned', Support(10.0, 'vertical_spring', k_vert=0.0)]}, 'supports[1].k_vert'),
    ({'supports': ['pinned', Support(10.0, 'rotational_spring', k_rot=-1.0)]}, 'supports[1].k_rot'),
    ({'point_masses': [(12.0, 1.0)]}, 'point_masses[0].x'),
    ({'added_mass': -1.0}, 'added_mass'),
])
def test_bad_beam_input_names_the_field(kwargs, field):
    args = {'spans': [10.0], 'elements_per_span': 4, 'sections': SEC, 'supports': ['pinned', 'roller']}
    args.update(kwargs)
    with pytest.raises(FieldError) as err:
        build_beam(**args)
    assert err.value.field == field
    assert field in str(err.value)


def test_bad_section_and_poisson():
    with pytest.raises(ValueError, match='E'):
        Section(E=-1.0, G=1.0, A=1.0, I=1.0, J=1.0, rho=1.0, width=1.0)
    with pytest.raises(ValueError, match='width'):
        Section(E=1.0, G=1.0, A=1.0, I=1.0, J=1.0, rho=1.0, width=0.0)
    with pytest.raises(ValueError, match='nu'):
        shear_modulus(2e11, 0.7)
    assert shear_modulus(2.06e11, 0.28) == pytest.approx(2.06e11 / 2.56)
    with pytest.raises(ValueError, match='n_modes'):
        modal_analysis(build_beam([L], 2, SEC, ['pinned', 'roller']), 0)


def test_values_accept_2d_points_with_broadcast_offsets():
    basis = modal_analysis(build_beam([L], 10, SEC, ['pinned', 'roller']), 6)
    x = np.linspace(-1, 11, 24).reshape(6, 4)
    y = np.array([-0.5, 0.0, 0.2, 0.6])  # one offset per column
    got = basis.shapes.values(x, y)
    expect = basis.shapes.values(x.ravel(), np.tile(y, 6))
    np.testing.assert_array_equal(got, expect)
    assert got.shape == (24, 6)


def test_compiled_shape_interpolation_matches_sparse_shape_functions():
    """BeamModeShapes' compiled interpolation uses the same Hermite/linear shape functions as
    ``shape_function_matrix`` (which the static influence lines use): both must agree to round-off."""
    from vbi_twin.model.beam import shape_function_matrix

    sec = Section.from_poisson(3e10, 0.2, 2.0, 0.8, 1.1, 2500.0, 6.0)
    beam = build_beam([12.0, 18.0], [7, 11], sec, ['pinned', 'pinned', 'roller'])
    shapes = modal_analysis(beam, 8).shapes
    rng = np.random.default_rng(5)
    x = rng.uniform(-2.0, 32.0, 500)
    y = rng.uniform(-3.0, 3.0, 500)
    flat = shapes.nodal.reshape(-1, shapes.nodal.shape[2])
    for derivative, fn in ((0, shapes.values), (1, shapes.slopes)):
        ref = shape_function_matrix(shapes.node_x, x, y, derivative=derivative) @ flat
        assert np.allclose(fn(x, y), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
