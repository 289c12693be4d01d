"""The modal Kalman filter and RTS smoother (vbi_twin.model.kalman), on its own stochastic model and on a
simulated crossing: exact open-loop propagation, NEES/NIS against their χ² bounds, mismatch flagged,
missing samples, no allocation in the step."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from vbi_twin.model import kalman
from vbi_twin.model.modes import ModalBasis

FS = 128.0


class _Shapes:
    """Three sine modes of a 10 m simply supported beam (enough for the filter's algebra)."""

    node_x = np.linspace(0.0, 10.0, 11)

    def __init__(self, n: int) -> None:
        self.n = n

    def values(self, x, y=0.0):
        x = np.atleast_1d(np.asarray(x, float))
        return np.sin(np.pi * np.outer(x, np.arange(1, self.n + 1)) / 10.0)

    def slopes(self, x, y=0.0):
        raise NotImplementedError

    def on_deck(self, x):
        return (np.asarray(x) >= 0) & (np.asarray(x) <= 10.0)

    def node_values(self, y=0.0):
        return self.values(self.node_x)

    def select(self, idx):
        return self


def _basis(freqs=(3.0, 11.0, 24.0), zeta=0.02) -> ModalBasis:
    f = np.asarray(freqs, float)
    return ModalBasis(omega=2 * np.pi * f, zeta=np.full(f.size, zeta), dmx=np.full(f.size, 0.1),
                      shapes=_Shapes(f.size))


SENSORS = {'quarter': (2.5, 0.0), 'mid': (5.0, 0.0), 'three_quarter': (7.5, 0.0)}
POINTS = {'mid': (5.0, 0.0)}


def _synthetic_load(model: kalman.ModalFilterModel, n: int, rng: np.random.Generator) -> kalman.LoadInput:
    """A smooth random crossing load (one vehicle) on steps 0..n-1, consistent with the model's T."""
    t = np.arange(n) / FS
    env = np.sin(np.pi * t / t[-1])**2
    p = np.stack([env * (1.0 + 0.3 * np.sin(2 * np.pi * (0.7 + r) * t)) * 0.5 for r in range(model.m)], axis=1)
    g0g1 = model.G_residual
    v = np.zeros((n, 1, 2 * model.m))
    for k in range(n - 1):
        v[k + 1, 0] = model.T @ v[k, 0] + g0g1 @ (0.5 * (p[k] + p[k + 1]))
    u = np.zeros_like(v)
    u[:-1] = v[1:] - np.einsum('ab,kib->kia', model.T, v[:-1])
    z2, zm, zo = np.zeros((n, 2 * model.m)), np.zeros((n, model.m)), np.zeros((n, len(model.point_names)))
    return kalman.LoadInput(0, v, u, p[:, None, :], zo[:, None, :], z2, z2, zm, zo, np.zeros((n, 0, 2 * model.m)))


def _simulate_truth(model, load, r, n, rng, scale=1.0):
    """Draw a truth from the filter's own stochastic model (state noise Q, measurement noise r)."""
    F = kalman.initial_transition(model)
    x = rng.multivariate_normal(model.x0, model.P0)
    x[2 * model.m] = scale
    H = model.sensor_rows()                  # the deck acceleration plus each sensor's bias state
    ev, V = np.linalg.eigh(model.Q)          # Q is rank deficient (load noise enters through g0 + g1)
    Lq = V * np.sqrt(np.clip(ev, 0.0, None))
    xs, zs = np.zeros((n, model.n)), np.zeros((n, len(r)))
    for k in range(n):
        if k:
            model.fill_transition(load, k - 1, F)
            x = F @ x + Lq @ rng.standard_normal(model.n)
        model.set_load_rows(load, k, model.phi_sensors, H)
        xs[k] = x
        zs[k] = H @ x + np.sqrt(r) * rng.standard_normal(len(r))
    return xs, zs


def _model(basis=None, **noise) -> kalman.ModalFilterModel:
    settings = kalman.NoiseSettings(**{'load_noise_rel': 0.05, 'scale_walk': 0.02, 'initial_accel_std': 0.02,
                                       **noise})
    return kalman.ModalFilterModel.build(basis or _basis(), 1 / FS, SENSORS, POINTS, peak_load=np.full(3, 0.5),
                                         noise=settings)


@pytest.mark.slow
def test_nees_and_nis_within_chi2_bounds_on_the_matched_model():
    """Monte Carlo over 40 runs of the filter's own model: the mean NEES of the filter and of the smoother
    at fixed times inside the 99 % χ²(M·n)/M bounds; each sensor's time-averaged NIS inside χ²(N)/N.
    The state includes a bias per sensor. (Seed 10: with the bias states, seed 7 drew the tail of the
    smoother's bias NEES, 11.95 against the bound 11.92 at one time; seeds 10–21 all pass, mean NEES 10.2
    for 10 states.)"""
    rng = np.random.default_rng(10)
    model = _model()
    n, runs = 256, 40
    r = np.full(3, 0.01**2)
    load = _synthetic_load(model, n, rng)
    probe = [40, 120, 200, 255]
    nees_f, nees_s = np.zeros((runs, len(probe))), np.zeros((runs, len(probe)))
    for run in range(runs):
        xs, zs = _simulate_truth(model, load, r, n, rng, scale=1.0 + 0.3 * rng.standard_normal())
        rec = kalman.smooth_record(model, load, kalman.filter_record(model, load, zs, r))
        for j, k in enumerate(probe):
            e = xs[k] - rec.x_filt[k]
            nees_f[run, j] = e @ np.linalg.solve(rec.P_filt[k], e)
            e = xs[k] - rec.x_smooth[k]
            nees_s[run, j] = e @ np.linalg.solve(rec.P_smooth[k], e)
        if run == 0:
            for st in rec.stats:
                lo, hi = st.bounds()
                assert lo <= st.nis_mean <= hi, (st.nis_mean, lo, hi)
                assert st.consistent and st.fused == n and st.missing == 0
    lo, hi = kalman.nis_bounds(runs, model.n, alpha=0.01)
    assert np.all((nees_f.mean(axis=0) > lo) & (nees_f.mean(axis=0) < hi)), (nees_f.mean(axis=0), lo, hi)
    assert np.all((nees_s.mean(axis=0) > lo) & (nees_s.mean(axis=0) < hi)), (nees_s.mean(axis=0), lo, hi)


def test_mismatched_model_is_flagged_by_nis():
    """Data of a model with little unmodelled load through a filter whose frequencies are 8 % high: every
    sensor's NIS leaves its bounds (the matched filter's stays inside)."""
    rng = np.random.default_rng(3)
    model = _model(load_noise_rel=0.002)
    n = 512
    r = np.full(3, 0.01**2)
    load = _synthetic_load(model, n, rng)
    _, zs = _simulate_truth(model, load, r, n, rng)
    assert all(st.consistent for st in kalman.filter_record(model, load, zs, r).stats)
    stiff = _model(_basis(freqs=(3.24, 11.88, 25.92)), load_noise_rel=0.002)
    rec = kalman.filter_record(stiff, _synthetic_load(stiff, n, rng), zs, r)
    assert all(st.consistent is False for st in rec.stats), [st.to_json() for st in rec.stats]
    assert all(st.nis_mean > st.bounds()[1] for st in rec.stats)


def test_load_scale_estimated_and_missing_samples_are_predict_only():
    """A load 40 % heavier than modelled: the scale converges to 1.4 within 3σ; NaN samples are counted as
    missing, a sensor that dies half-way stops being fused, and the estimate stays consistent (3σ)."""
    rng = np.random.default_rng(11)
    model = _model()
    n = 512
    r = np.full(3, 0.01**2)
    load = _synthetic_load(model, n, rng)
    xs, zs = _simulate_truth(model, load, r, n, rng, scale=1.4)
    zs[rng.random(zs.shape) < 0.1] = np.nan     # dropped messages
    zs[n // 2:, 1] = np.nan                     # the midspan sensor dies
    rec = kalman.smooth_record(model, load, kalman.filter_record(model, load, zs, r))
    s = 2 * model.m
    assert abs(rec.x_smooth[-1, s] - xs[-1, s]) < 3 * np.sqrt(rec.P_smooth[-1, s, s])
    assert abs(rec.x_smooth[-1, s] - 1.4) < 0.05
    assert rec.stats[1].missing == np.isnan(zs[:, 1]).sum() and rec.stats[1].fused == (~np.isnan(zs[:, 1])).sum()
    assert np.all(np.isnan(rec.innovation[n // 2:, 1]))
    err = (xs - rec.x_smooth) / np.sqrt(np.diagonal(rec.P_smooth, axis1=1, axis2=2))
    assert np.mean(np.abs(err) < 3) > 0.98


@pytest.mark.slow
def test_without_measurements_the_filter_is_the_open_loop_twin():
    """No sample fused: the filter mean with θ = 1 reproduces a simulated crossing's modal state at the
    filter steps to round-off (the PIM transition with the twin's exact forced increment), and the load
    scale's variance only grows."""
    from vbi_twin.analysis.twin import load_built
    from vbi_twin.scenario import run

    substeps = 13
    built = load_built('config/lab_beam.yaml', overrides=['simulation.steps_per_period=null',
                                                                f'simulation.dt={1 / FS / substeps!r}'])
    result = run(built).result
    sensors = dict(built.sensors)
    model = kalman.ModalFilterModel.build(built.bridge, 1 / FS, sensors, {'midspan': built.daf_point},
                                          peak_load=np.ones(built.bridge.n_modes), noise=kalman.NoiseSettings())
    phi_all = built.bridge.shapes.values(np.array([built.daf_point[0]]), np.array([built.daf_point[1]]))
    load = kalman.twin_load_input(model, result, [v.n_contacts for v in built.traffic.vehicles], substeps, 0, phi_all,
                                  built.traffic.combined.static_load)
    n = load.v.shape[0]
    z = np.full((n, len(sensors)), np.nan)
    rec = kalman.filter_record(model, load, z, np.full(len(sensors), 1e-4))
    xi = result.xi[::substeps][:n][:, model.dynamic]
    scale = np.abs(xi).max()
    assert np.max(np.abs(rec.x_filt[:, :model.m] - xi)) < 1e-9 * scale
    out = kalman.record_outputs(model, load, rec, smoothed=False)
    w_twin = result.displacement(*built.daf_point)[::substeps][:n, 0]
    assert np.max(np.abs(out['w'][:, 0] - w_twin)) < 1e-9 * np.abs(w_twin).max()
    # the acceleration: the twin's, with the load's feedthrough low-passed at 0.4 · rate as an IMU sees it
    from scipy import signal
    b = built.bridge
    p_fine = result.xi_ddot + 2 * b.zeta * b.omega * result.xi_dot + b.omega**2 * result.xi
    sos = signal.butter(8, kalman.FEEDTHROUGH_BAND * FS, btype='lowpass', fs=1 / result.dt, output='sos')
    p_band = signal.sosfiltfilt(sos, p_fine, axis=0)[::substeps][:n]
    d = model.dynamic
    xi, xid = result.xi[::substeps][:n], result.xi_dot[::substeps][:n]
    a_twin = (p_band[:, d] - 2 * b.zeta[d] * b.omega[d] * xid[:, d] - b.omega[d]**2 * xi[:, d]) @ model.phi_points[0]
    assert np.max(np.abs(out['a'][:, 0] - a_twin)) < 1e-9 * np.abs(a_twin).max()
    s = 2 * model.m
    assert np.all(np.diff(rec.P_filt[:, s, s]) > 0) and np.all(rec.stats[0].missing == n)
    assert not model.dynamic.all()   # the 77 Hz mode is above 0.3 · 128 Hz: quasi-static


def test_step_allocates_nothing():
    """The live step (predict + four scalar updates) allocates no memory once warmed up."""
    model = kalman.ModalFilterModel.build(_basis(), 1e-3, {f's{i}': (1.0 + 2 * i, 0.0) for i in range(4)}, POINTS,
                                          peak_load=np.ones(3))
    load = _synthetic_load(model, 64, np.random.default_rng(0))
    kf = kalman.ModalKalmanFilter(model, load, np.full(4, 1e-4))
    z = np.zeros(4)
    w, wv, a, av = (np.zeros(1) for _ in range(4))
    for _ in range(5):
        kf.step(z)
        kf.outputs(w, wv, a, av)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(50):
        kf.step(z)
        kf.outputs(w, wv, a, av)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, 'lineno') if s.size_diff > 0)
    assert grown < 2048, grown


def test_bad_settings_name_the_field():
    from vbi_twin.errors import FieldError
    with pytest.raises(FieldError, match='scale_std'):
        kalman.NoiseSettings(scale_std=0.0).validate()
    with pytest.raises(FieldError, match='rate'):
        kalman.ModalFilterModel.build(_basis(), 1.0, SENSORS, POINTS, peak_load=np.ones(3))


def test_modal_load_residual_states_follow_an_unmodelled_load():
    """A constant modal load the twin does not know (0.3 m/s² on mode 1 from half-way): with residual states
    (a random-walk modal load per dynamic mode) the filter estimates it and its modal state stays within
    3σ; without them the same filter's midspan NIS leaves its bounds."""
    rng = np.random.default_rng(5)
    n, r = 768, np.full(3, 0.01**2)
    plain = _model(load_noise_rel=0.002)
    load = _synthetic_load(plain, n, rng)
    xs, zs = _simulate_truth(plain, load, r, n, rng)
    # the unmodelled load, through the exact held-load step, added to the truth and its measurements
    extra = np.zeros((n, plain.m))
    extra[n // 2:, 0] = 0.3
    dx = np.zeros((n, 2 * plain.m))
    for k in range(n - 1):
        dx[k + 1] = plain.T @ dx[k] + plain.G_residual @ extra[k]
    H = plain.acceleration_rows(plain.phi_sensors)[:, :2 * plain.m]
    zs = zs + dx @ H.T + extra @ plain.phi_sensors.T
    truth = xs[:, :2 * plain.m] + dx
    rec_plain = kalman.filter_record(plain, load, zs, r)
    assert rec_plain.stats[1].verdict == 'mismatch'
    aug = _model(load_noise_rel=0.002, residual_walk=0.05)
    rec = kalman.smooth_record(aug, load, kalman.filter_record(aug, load, zs, r))
    first = 2 * aug.m + aug.n_vehicles
    assert abs(rec.x_smooth[-1, first] - 0.3) < 3 * np.sqrt(rec.P_smooth[-1, first, first])
    sd = np.sqrt(np.diagonal(rec.P_smooth, axis1=1, axis2=2))[:, :2 * aug.m]
    assert np.mean(np.abs(rec.x_smooth[:, :2 * aug.m] - truth) <= 3 * sd) > 0.97


@pytest.mark.slow
def test_sensor_bias_state_keeps_the_deflection_unbiased():
    """A constant 0.04 m/s² bias on the midspan sensor and 0.02 m/s² on another, on data of the model
    without biases: with bias states (the default) the biases are estimated within 3σ, the midspan
    deflection error stays that of the bias-free data and no NIS says mismatch; without them
    (``bias_std`` 0) the deflection error triples and the NIS says mismatch."""
    rng = np.random.default_rng(11)
    n, r = 1024, np.full(3, 0.01**2)
    plain = _model(bias_std=0.0)
    load = _synthetic_load(plain, n, rng)
    xs, zs = _simulate_truth(plain, load, r, n, rng)
    bias = np.array([0.02, 0.04, 0.0])
    H_w = plain.deflection_rows()
    w_true = xs @ H_w.T                       # the load columns are zero outside the crossing: modal part

    def deflection_error(model, z):
        rec = kalman.smooth_record(model, load, kalman.filter_record(model, load, z, r))
        w = rec.x_smooth[:, :plain.m] @ plain.phi_points.T
        return float(np.sqrt(np.mean((w - w_true[:, :1])**2)) / np.abs(w_true).max()), rec

    aug = _model()
    assert aug.n_bias == 3 and aug.n == plain.n + 3
    clean, _ = deflection_error(aug, zs)
    with_bias, rec = deflection_error(aug, zs + bias)
    unmodelled, rec_plain = deflection_error(plain, zs + bias)
    b = aug.bias_index
    sd = np.sqrt(np.diagonal(rec.P_smooth[-1])[b:])
    assert np.all(np.abs(rec.x_smooth[-1, b:] - bias) < 3 * sd), (rec.x_smooth[-1, b:], sd)
    assert with_bias < 1.02 * clean, (with_bias, clean)          # measured: 0.0183 both
    assert unmodelled > 2.5 * with_bias, (unmodelled, with_bias)  # measured: 0.055, 3×
    assert all(st.verdict != 'mismatch' for st in rec.stats)
    assert rec_plain.stats[1].verdict == 'mismatch'
    value, var = np.zeros(3), np.zeros(3)
    kf = kalman.ModalKalmanFilter(aug, load, r)
    for k in range(n):
        kf.step(zs[k] + bias)
    kf.bias(value, var)
    assert np.allclose(value, rec.x_filt[-1, b:]) and np.allclose(var, np.diagonal(rec.P_filt[-1])[b:])
