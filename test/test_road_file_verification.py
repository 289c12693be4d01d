"""Road profiles written by hand: VBI-2D's four verification cases against an independent ODE solution.

The cases (Cantero, VBI-2D, ``V01_Analytical_Verification_Examples.m``): a 25 m simply supported beam
(E = 3.5e10 Pa, I = 1.3901 m⁴, 18 358 kg/m) crossed at 25 m/s by a 5 750 kg sprung mass on a
1 595 kN/m spring: (1) on a smooth road; (2) over a ramp rising 0.01 m linearly from L/3 to L/2;
(3) the same with a 400 kN·s/m damper; (4) the same accelerating at 10 m/s². Each is written as a
user would: a scenario file and the ramp as a four-point CSV. The reference integrates the same modal
vehicle–bridge ODE, with the analytical sine modes of the beam, by ``solve_ivp`` (DOP853, rtol 1e-10)
piece by piece between the ramp's kinks, sharing no code with the engine.

Step: 0.25 ms. Where the road's slope jumps (the ramp's corners) a damper's force jumps within a
step, which the step's linear contact force misses by about dt × jump: first order at the corner only
(damped ramp: history error 2e-3 at 1 ms, 1.1e-3 at 0.5 ms, 5e-4 at 0.25 ms; without a damper 3e-5 at
1 ms). docs/engine.md gives the rule.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

from vbi_twin.model.roughness import profile_from_samples
from vbi_twin.scenario import build, load_scenario, run

L, E, I, MASS_PER_M = 25.0, 3.5e10, 1.3901, 18358.0
M_V, K_V, C_V, V0, G = 5750.0, 1595e3, 40e4, 25.0, 9.81
RAMP = ((0.0, 0.0), (L / 3, 0.0), (L / 2, 0.01), (L, 0.01))   # x (m), elevation (m)
N_MODES = 6       # the same truncation in the engine and the reference (the 6th mode: 147 Hz)
RTOL = 1e-10     # solve_ivp; 1e-12 changes the reference by < 1e-7 of its peak
CASES = {  # name: (ramp, damper, acceleration)
    'sprung_mass': (False, False, 0.0),
    'ramp': (True, False, 0.0),
    'ramp_damped': (True, True, 0.0),
    'ramp_accelerating': (True, True, 10.0),
}


def scenario_file(tmp_path, ramp: bool, damped: bool, accel: float):
    """The case as a user writes it: a scenario YAML and, for the ramp, a four-point CSV."""
    road = {'type': 'smooth'}
    if ramp:
        (tmp_path / 'ramp.csv').write_text('x_m,elevation_m\n' + ''.join(f'{x!r},{r!r}\n' for x, r in RAMP))
        road = {'type': 'file', 'file': 'ramp.csv'}
    data = {
        'name': 'vbi2d_verification',
        'bridge': {'type': 'beam', 'spans': [L], 'elements_per_span': 40, 'torsion': False,
                   'section': {'E': E, 'nu': 0.2, 'A': 7.3432, 'I': I, 'rho': MASS_PER_M / 7.3432, 'width': 1.0},
                   'supports': ['pinned', 'roller']},
        'modes': {'count': N_MODES, 'selection': 'all', 'damping': {'type': 'none'}},
        'vehicles': [{'type': 'sprung_mass', 'mass': M_V, 'k': K_V, 'c': C_V if damped else 0.0,
                      'speed': V0, 'accel': accel, 'entry_x': 0.0}],
        'road': road,
        'simulation': {'dt': 2.5e-4, 'gravity': G},
        'sensors': [{'name': 'midspan', 'x': L / 2}],
        'daf': {'x': L / 2},
    }
    path = tmp_path / 'vbi2d.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def reference_midspan(t_out: np.ndarray, ramp: bool, damped: bool, accel: float) -> np.ndarray:
    """Midspan deflection (m, up) from the modal ODE with sine modes, integrated between the kinks."""
    i = np.arange(1, N_MODES + 1)
    omega = (i * np.pi / L) ** 2 * np.sqrt(E * I / MASS_PER_M)
    scale = np.sqrt(2.0 / (MASS_PER_M * L))            # mass-normalised sin(iπx/L)
    c = C_V if damped else 0.0
    rx, rz = np.array(RAMP).T
    slopes = np.diff(rz) / np.diff(rx)

    def road(x: float) -> tuple[float, float]:
        if not ramp:
            return 0.0, 0.0
        k = min(max(int(np.searchsorted(rx, x, side='right')) - 1, 0), len(slopes) - 1)
        return float(np.interp(x, rx, rz)), float(slopes[k])

    k_i = i * np.pi / L
    out_rate = np.zeros(2 * N_MODES + 2)

    def rhs(t: float, s: np.ndarray) -> np.ndarray:
        q, qd, z, zd = s[:N_MODES], s[N_MODES:2 * N_MODES], s[-2], s[-1]
        x, v = V0 * t + 0.5 * accel * t**2, V0 + accel * t
        on = 0.0 <= x <= L
        phi = scale * np.sin(k_i * x) * on
        dphi = scale * k_i * np.cos(k_i * x) * on
        r, drdx = road(x)
        force = K_V * (phi @ q + r - z) + c * (phi @ qd + v * (dphi @ q) + v * drdx - zd)  # up on the vehicle
        out_rate[:N_MODES] = qd
        out_rate[N_MODES:2 * N_MODES] = -omega**2 * q - phi * (M_V * G + force)
        out_rate[-2], out_rate[-1] = zd, force / M_V
        return out_rate.copy()

    def time_at(x: float) -> float:
        return x / V0 if accel == 0 else (np.sqrt(V0**2 + 2 * accel * x) - V0) / accel

    breaks = [0.0] + ([time_at(L / 3), time_at(L / 2)] if ramp else []) + [t_out[-1]]
    state = np.zeros(2 * N_MODES + 2)
    out = np.zeros((t_out.size, 2 * N_MODES + 2))
    for t0, t1 in zip(breaks[:-1], breaks[1:], strict=True):
        sel = (t_out >= t0) & (t_out <= t1)
        sol = solve_ivp(rhs, (t0, t1), state, method='DOP853', rtol=RTOL, atol=1e-14, dense_output=True)
        out[sel] = sol.sol(t_out[sel]).T
        state = sol.y[:, -1]
    return out[:, :N_MODES] @ (scale * np.sin(i * np.pi / 2))


@pytest.mark.slow
@pytest.mark.parametrize('case', list(CASES))
def test_vbi2d_verification_case_matches_ode_to_0p1_percent(tmp_path, case):
    ramp, damped, accel = CASES[case]
    outcome = run(build(load_scenario(scenario_file(tmp_path, ramp, damped, accel))))
    res = outcome.result
    w = res.displacement(L / 2)[:, 0]
    w_ref = reference_midspan(res.t, ramp, damped, accel)
    peak_ref = np.max(np.abs(w_ref))
    assert abs(np.max(np.abs(w)) / peak_ref - 1) < 1e-3
    assert np.max(np.abs(w - w_ref)) / peak_ref < 1e-3
    if ramp:  # the ramp lifts the peak well above the smooth crossing's (a spline through 4 points cuts it)
        assert peak_ref > 4.5e-4


@pytest.mark.parametrize('interpolation', ['linear', 'pchip', 'cubic'])
def test_slope_is_the_derivative_of_the_elevation(interpolation):
    x = np.array([0.0, 1.0, 2.5, 3.0, 5.0])
    r = np.array([0.0, 0.0, 0.02, 0.015, 0.015])
    prof = profile_from_samples(x, r, interpolation=interpolation)
    assert np.allclose(prof.elevation(x), r, atol=1e-15)
    xs = np.linspace(0.01, 4.99, 997)
    xs = xs[np.min(np.abs(xs[:, None] - x[None, :]), axis=1) > 2e-3]     # away from the kinks
    h = 1e-6
    numeric = (prof.elevation(xs + h) - prof.elevation(xs - h)) / (2 * h)
    assert np.allclose(prof.slope(xs), numeric, rtol=0, atol=1e-7)
    if interpolation == 'linear':   # exactly the segments a user wrote
        assert np.allclose(prof.elevation([1.75]), [0.01]) and np.allclose(prof.slope([1.75]), [0.02 / 1.5])
    if interpolation != 'cubic':    # no overshoot beyond the samples
        assert prof.elevation(xs).max() <= r.max() + 1e-15 and prof.elevation(xs).min() >= -1e-15
