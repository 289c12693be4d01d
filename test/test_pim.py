"""PIM: Zhong's 2^N exponential against scipy.linalg.expm, the exact linear-load step, and an
undamped SDOF propagated 10⁶ steps against its closed form."""

import numpy as np
import pytest
import scipy.linalg

from vbi_twin.model.pim import linear_load_step, modal_state_matrix, modal_step_matrices, zhong_expm


@pytest.mark.parametrize("seed", range(5))
def test_zhong_matches_expm_random(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(6, 6))
    dt = 0.37
    E = zhong_expm(A, dt)
    ref = scipy.linalg.expm(A * dt)
    assert np.max(np.abs(E - ref)) <= 1e-12 * max(1.0, np.max(np.abs(ref)))


def test_zhong_matches_expm_modal_large_steps():
    # ω Δt from 0.01 to 50 rad (periods far shorter than the step), with damping
    omega = np.logspace(0, 3.7, 40)
    zeta = np.linspace(0, 0.1, 40)
    dt = 1e-2
    H = modal_state_matrix(omega, zeta)
    E = zhong_expm(H, dt)
    for r in range(omega.size):
        ref = scipy.linalg.expm(H[r] * dt)
        assert np.allclose(E[r], ref, rtol=0, atol=1e-11 * max(1.0, np.abs(ref).max()))


def test_linear_load_step_matches_errata_eq10():
    # invertible H: Eq. (10) as corrected in docs/paper.md: v1 = T[v0 + H⁻¹(f0 + H⁻¹r)] − H⁻¹(f0 + H⁻¹r + rΔt)
    rng = np.random.default_rng(3)
    H = modal_state_matrix(np.array([7.0]), np.array([0.05]))[0]
    dt = 0.05
    v0, f0, f1 = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
    r = (f1 - f0) / dt
    T, G0, G1 = linear_load_step(H, dt)
    Hi = np.linalg.inv(H)
    T_ref = scipy.linalg.expm(H * dt)
    ref = T_ref @ (v0 + Hi @ (f0 + Hi @ r)) - Hi @ (f0 + Hi @ r + r * dt)
    assert np.allclose(T @ v0 + G0 @ f0 + G1 @ f1, ref, rtol=1e-12, atol=1e-14)


def test_linear_load_step_singular_rigid_body():
    # free mass (H singular): x'' = f(t) linear ⇒ exact polynomial solution
    H = np.array([[0.0, 1.0], [0.0, 0.0]])
    dt = 0.3
    T, G0, G1 = linear_load_step(H, dt)
    x0, v0, a0, a1 = 0.2, -1.0, 3.0, 5.0
    v1 = T @ [x0, v0] + G0 @ [0, a0] + G1 @ [0, a1]
    j = (a1 - a0) / dt
    assert v1[0] == pytest.approx(x0 + v0 * dt + a0 * dt**2 / 2 + j * dt**3 / 6, rel=1e-13)
    assert v1[1] == pytest.approx(v0 + a0 * dt + j * dt**2 / 2, rel=1e-13)


def test_forced_sdof_linear_load_is_exact():
    # ramp load on a damped SDOF: step matrices integrate a piecewise-linear load exactly
    omega, zeta, dt = 5.0, 0.03, 0.2
    sm = modal_step_matrices(np.array([omega]), np.array([zeta]), dt)
    from scipy.integrate import solve_ivp
    p = lambda t: 2.0 * t  # noqa: E731  linear in time: exact for every step
    sol = solve_ivp(lambda t, y: [y[1], p(t) - 2 * zeta * omega * y[1] - omega**2 * y[0]], (0, 20 * dt),
                    [0, 0], rtol=1e-12, atol=1e-14, t_eval=np.arange(21) * dt)
    v = np.zeros(2)
    for k in range(20):
        v = sm.T[0] @ v + sm.g0[0] * p(k * dt) + sm.g1[0] * p((k + 1) * dt)
    assert np.allclose(v, sol.y[:, -1], rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_undamped_free_vibration_exact_over_a_million_steps():
    omega = 2 * np.pi * 3.0
    dt = 1e-3
    n = 1_000_000
    T = modal_step_matrices(np.array([omega]), np.array([0.0]), dt).T[0]
    t00, t01, t10, t11 = T.ravel()
    x, v = 1.0, 0.0
    for _ in range(n):
        x, v = t00 * x + t01 * v, t10 * x + t11 * v
    tn = n * dt
    # closed form x = cos ωt, v = −ω sin ωt; energy ½(v² + ω²x²) = ½ω². Round-off accumulates at most
    # ~ n·ε over n steps (a Newmark step would be off by ~(ωΔt)²/12 per period in phase instead).
    roundoff = 4 * n * np.finfo(float).eps
    assert abs(x - np.cos(omega * tn)) < roundoff
    assert abs(v / omega + np.sin(omega * tn)) < roundoff
    assert abs((v**2 + omega**2 * x**2) / omega**2 - 1.0) < roundoff


def test_modal_response_is_the_closed_form_and_the_same_both_ways():
    # two damped modes from (ξ0, ξ'0) under a ramp load p = c·t: the closed-form particular solution
    # ξ_p = (c t − 2ζω c/ω²)/ω² plus the damped free vibration that matches the initial state
    from types import SimpleNamespace

    from vbi_twin.model import jit
    from vbi_twin.model.steppers import modal_response
    omega, zeta, dt, c = np.array([4.0, 11.0]), np.array([0.02, 0.05]), 0.01, np.array([3.0, -2.0])
    basis = SimpleNamespace(omega=omega, zeta=zeta)
    t = np.arange(400) * dt
    p = c * t[:, None]
    xi0, xid0 = np.array([0.1, -0.02]), np.array([0.0, 0.3])
    with jit.way(True):
        xi, xid, xidd = modal_response(basis, dt, p, xi0, xid0)
    with jit.way(False):
        xi_py, xid_py, _ = modal_response(basis, dt, p, xi0, xid0)
    assert np.array_equal(xi, xi_py) and np.array_equal(xid, xid_py)
    a = c / omega**2
    b = -2 * zeta * c / omega**3
    wd = omega * np.sqrt(1 - zeta**2)
    A = xi0 - b
    B = (xid0 - a + zeta * omega * A) / wd
    decay = np.exp(-zeta * omega * t[:, None])
    exact = a * t[:, None] + b + decay * (A * np.cos(wd * t[:, None]) + B * np.sin(wd * t[:, None]))
    assert np.max(np.abs(xi - exact)) < 1e-12
    sigma, cos, sin = zeta * omega, np.cos(wd * t[:, None]), np.sin(wd * t[:, None])
    exact_d = a + decay * ((B * wd - sigma * A) * cos - (A * wd + sigma * B) * sin)
    assert np.max(np.abs(xid - exact_d)) < 1e-11
    assert np.max(np.abs(xidd - (p - 2 * sigma * exact_d - omega**2 * exact))) < 1e-9
