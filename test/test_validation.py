"""Engine validation against analytical and published references.

References: Frýba (1972/2013), Vibration of Solids and Structures under Moving Loads, §1.3 — series
solution of a simply supported beam under a constant moving force; Lin & Trethewey (1990) through the
paper's Tab. 3 (Tab. 1–2 as read in docs/paper.md); an independent scipy ``solve_ivp`` integration of the same
modal ODE for the sprung mass.
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from vbi_twin.model import vehicles as vm
from vbi_twin.model.beam import Section, build_beam
from vbi_twin.model.coupling import Traffic, simulate
from vbi_twin.model.influence import static_influence_lines
from vbi_twin.model.kinematics import crossing_duration, entering_path
from vbi_twin.model.modes import Damping, modal_analysis
from vbi_twin.model.newmark import newmark_modal
from vbi_twin.model.response import point_response, refined_peak_abs

# Lin & Trethewey beam (paper Tab. 1)
L, E, I, RHO, A = 1.1938, 10.48e10, 0.9448e-5, 2960.2, 0.0051
EI, MU = E * I, RHO * A
OMEGA1 = (np.pi / L) ** 2 * np.sqrt(EI / MU)
T1 = 2 * np.pi / OMEGA1


@pytest.fixture(scope="module")
def beam():
    return build_beam([L], 20, Section.from_poisson(E, 0.3, A, I, 2 * I, RHO, 0.1), ["pinned", "pinned"],
                      torsion=False)


def fryba_midspan(P: float, v: float, t: np.ndarray, n_terms: int = 200) -> np.ndarray:
    """Midspan deflection (m, downward +) of an SS beam under force P moving at v (undamped series)."""
    w = np.zeros_like(t)
    for n in range(1, n_terms + 1, 2):  # even terms vanish at midspan
        wn = (n * np.pi / L) ** 2 * np.sqrt(EI / MU)
        Om = n * np.pi * v / L
        w += (2 * P / (MU * L) / (wn**2 - Om**2) * (np.sin(Om * t) - Om / wn * np.sin(wn * t))
              * np.sin(n * np.pi / 2))
    return w


def moving_force_peak(basis, alpha: float, dt: float, P: float = 1000.0):
    v = alpha * OMEGA1 * L / np.pi
    veh = vm.moving_forces([P])
    path = entering_path(veh.contact_x, v)
    res = simulate(basis, Traffic((veh,), (path,)), dt, crossing_duration(path, veh.contact_x, L))
    peak = refined_peak_abs(res.t, res.displacement(L / 2)[:, 0], res.velocity(L / 2)[:, 0])
    t_ref = np.linspace(0, L / v, 40001)
    ref = np.max(fryba_midspan(P, v, t_ref))
    return float(peak), float(ref), res, v


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2, 0.3, 0.5, 0.8])
def test_moving_force_matches_fryba(beam, alpha):
    basis = modal_analysis(beam, 10)
    peak, ref, _, _ = moving_force_peak(basis, alpha, T1 / 200)
    assert abs(peak / ref - 1) < 1e-3


@pytest.mark.parametrize("alpha", [0.1, 0.25, 0.5])
def test_large_step_pim_within_half_percent_and_beats_newmark(beam, alpha):
    """Δt = T1/20: PIM stays within 0.5 % of the analytical peak. Newmark (average acceleration) on the
    same modal system and load samples converges at second order in the time-history error, and at
    T1/20 is far less accurate than PIM."""
    basis = modal_analysis(beam, 10)
    peak, ref, res, v = moving_force_peak(basis, alpha, T1 / 20)
    assert abs(peak / ref - 1) < 5e-3
    scale = np.max(fryba_midspan(1000.0, v, np.linspace(0, L / v, 4001)))
    err_pim = np.max(np.abs(-res.displacement(L / 2)[:, 0] - fryba_midspan(1000.0, v, res.t))) / scale
    mid = basis.shapes.values(np.array([L / 2]), 0.0)[0]

    def newmark_error(dt):
        t = np.arange(int(round(L / v / dt)) + 1) * dt
        p = -1000.0 * basis.dmx**2 * basis.shapes.values(v * t, 0.0)  # modal acceleration load
        u, _, _ = newmark_modal(basis.omega, basis.zeta, p, dt)
        return np.max(np.abs(-(u @ mid) - fryba_midspan(1000.0, v, t))) / scale

    errs = [newmark_error(T1 / n) for n in (20, 40, 80)]
    assert errs[0] > errs[1] > errs[2], errs
    assert 1.5 < np.log2(errs[0] / errs[1]) < 2.5, errs
    assert errs[0] > 5 * err_pim, (errs, err_pim)


SPEEDS = [103.8, 334.8, 502.2, 669.6, 837.1, 1004.5]
TAB3_CASE1_REF = [1.246, 1.381, 1.582, 1.665, 1.651, 1.590]
TAB3_CASE2_REF = [1.173, 1.342, 1.535, 1.616, 1.601, 1.550]  # reference [29] column (docs/paper.md)


def half_vehicle_daf(beam, speed, damped):
    basis = modal_analysis(beam, 10, Damping.rayleigh(0.02, 0.05) if damped else Damping.none())
    c = (88.68, 78.41) if damped else (0.0, 0.0)
    veh = vm.half_car_massless(4.4025, 0.56825, 2.164e6, 1.803e6, 0.348, 0.371, c[0], c[1], gravity=9.8)
    path = entering_path(veh.contact_x, speed)
    res = simulate(basis, Traffic((veh,), (path,)), 1e-5, crossing_duration(path, veh.contact_x, L))
    return point_response(res, static_influence_lines(beam, [L / 2]), [L / 2]).daf[0]


@pytest.mark.parametrize("speed,ref", list(zip(SPEEDS, TAB3_CASE1_REF, strict=True)))
def test_half_vehicle_case1_tab3(beam, speed, ref):
    assert abs(half_vehicle_daf(beam, speed, damped=False) / ref - 1) < 5e-3


@pytest.mark.parametrize("speed,ref", list(zip(SPEEDS, TAB3_CASE2_REF, strict=True)))
def test_half_vehicle_case2_tab3_reference_column(beam, speed, ref):
    assert abs(half_vehicle_daf(beam, speed, damped=True) / ref - 1) < 2.5e-2


@pytest.mark.slow
def test_sprung_mass_matches_solve_ivp(beam):
    """A sprung mass (20 % of the beam mass, f_v ≈ 0.6 f_1, damped) against RK (DOP853, rtol 1e-11)
    on the same modal ODE, convective term included."""
    basis = modal_analysis(beam, 6, Damping.rayleigh(0.02, 0.02))
    m_v = 0.2 * MU * L
    k = m_v * (0.6 * OMEGA1) ** 2
    c = 2 * 0.1 * np.sqrt(k * m_v)
    g = 9.81
    veh = vm.sprung_mass(m_v, k, c, gravity=g)
    v = 0.2 * OMEGA1 * L / np.pi
    path = entering_path(veh.contact_x, v)
    dur = crossing_duration(path, veh.contact_x, L)
    res = simulate(basis, Traffic((veh,), (path,)), T1 / 400, dur)
    m = basis.omega.size
    dmx2, om, ze = basis.dmx**2, basis.omega, basis.zeta
    P0 = m_v * g

    def rhs(t, s):
        xi, xid, z, zd = s[:m], s[m:2 * m], s[2 * m], s[2 * m + 1]
        x = np.array([v * t])
        phi, dphi = basis.shapes.values(x, 0.0)[0], basis.shapes.slopes(x, 0.0)[0]
        w, wd = phi @ xi, phi @ xid + v * (dphi @ xi)
        F = k * (w - z) + c * (wd - zd)
        xidd = dmx2 * phi * (-(P0 + F)) - 2 * ze * om * xid - om**2 * xi
        return np.concatenate([xid, xidd, [zd, F / m_v]])

    sol = solve_ivp(rhs, (0, res.t[-1]), np.zeros(2 * m + 2), method="DOP853", rtol=1e-11, atol=1e-16,
                    t_eval=res.t, max_step=T1 / 50)
    mid = basis.shapes.values(np.array([L / 2]), 0.0)[0]
    w_ref = sol.y[:m].T @ mid
    w = res.displacement(L / 2)[:, 0]
    scale = np.max(np.abs(w_ref))
    assert np.max(np.abs(w - w_ref)) / scale < 2e-4
    assert np.max(np.abs(res.vehicle_d[:, 0] - sol.y[2 * m])) / np.max(np.abs(sol.y[2 * m])) < 2e-4
