"""Identification of the traffic in one event as moving loads: no vehicle model is taken from the scenario.

The load model. Each vehicle on the deck is a set of one or two **axle groups** of constant vertical force
moving at one constant speed, ``direction`` +1 (``forward``: enters at x = 0, drives +x) or −1
(``reverse``: enters at x = L, drives −x), its front group entering at ``t_enter`` and the second group
``spacing`` m behind it. A group stands for the axles that the fit band cannot tell apart (a tandem, or a
whole two-axle truck at a short spacing); the gross mass is the sum of the group forces / g. The deck is
the scenario's modal basis, nothing else of the scenario is used: the bridge is what the user modelled,
the traffic is what the data say.

The response is linear in the group forces, so for given (direction, t_enter, speed, spacing) the forces
are a linear least-squares solution (variable projection); only those few numbers are searched.

Band, weighting, misfit (where the model can be trusted). A moving constant force explains the
quasi-static response of the deck; it does not explain what happens at and above the fundamental: the
deck's resonant response there is shaped by the vehicle's inertia on the deck (a moving mass, not a
force: on a 28 m girder an 18 t two-axle truck on a smooth road leaves 35 % of the 0–5 Hz response
unexplained and biases the gross mass by +12 % even with the true axle positions) and by the dynamic
axle forces a rough road drives (body bounce 1.5–3 Hz, axle hop 8–15 Hz, which excite the higher modes).
The fit therefore uses the **quasi-static band**: a low-pass (Butterworth, order 8, causal, the same
filter on data and model) at ``band_hz`` = 0.25 × the fundamental by default, −120 dB at the fundamental.
Measured on that truck with the true axle positions, the gross mass is within 2 % on ISO A and B roads at
0.25 × f1, within 3 % at 0.35 ×, and up to 27 % of the response is unexplained at 0.45 ×. Every sensor has
unit weight (the deck IMUs are alike); the misfit is the sum of squared differences over the sensors
and the window. The number of vehicles (one to ``max_vehicles``) is chosen by the Bayesian information
criterion with the number of independent samples of a band-limited signal, n_eff = 2·band·T (the
filtered residual is far from white, and all sensors see the same response), a richer model having to
lower it by more than ``bic_margin``, every vehicle weighing at least ``min_mass_kg``.

Cost set by the data. Modes up to ``dynamic_hz`` (default 0.45 × the IMU rate, the bag's bandwidth) are
integrated exactly (PIM, load linear within a step) at a step of the IMU period / ``oversample``; the
modes above enter quasi-statically (their static flexibility: ξ = p/ω², the force's passage far slower
than their period). A moving-force model has no coupling to limit the step, so the step is set by the
load history's linear interpolation: ``oversample`` is chosen so that the highest dynamic mode's
wavenumber changes phase by at most 0.1 rad per step at the fastest speed searched.

Uncertainty. The σ of every figure comes from the full Jacobian (nonlinear parameters and forces) with
the sandwich covariance over the residuals' cross-spectrum (``identify.sandwich_covariance``): coloured,
cross-correlated residuals. The residual of a vehicle whose dynamic forces are large is mostly that
forcing, so the band widens with the misfit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import optimize, signal

from vbi_twin.analysis.identify import LocalCubic, lag_misfits, sandwich_covariance
from vbi_twin.errors import FieldError

DIRECTIONS = {1: 'forward', -1: 'reverse'}
BAND_FACTOR = 0.25          # default fit band: this × the fundamental, Hz (the quasi-static band)
BAND_ORDER = 8              # Butterworth order of the fit's low-pass: −120 dB at the fundamental
FIT_GRID = 12.0             # the fit's grid rate is at least this × the band (decimated from the IMU rate)
TABLE_DX = 0.02             # m: the mode shapes along a lane are tabulated at this spacing (linear between)
TONNE_FORCE = 1000.0        # the linear parameters are masses in t: the unit load is 1000 kg × g


@dataclass(frozen=True)
class LoadFitSettings:
    """Search ranges and model choices (m/s, m, Hz, kg). See the module docstring."""

    speed_range: tuple[float, float]
    band_hz: float | None = None            # None: BAND_FACTOR × the fundamental
    max_vehicles: int = 3
    max_groups: int = 2
    spacing_range: tuple[float, float] = (2.0, 14.0)
    min_mass_kg: float = 1500.0             # a further vehicle lighter than this is not added
    bic_margin: float = 6.0                 # a richer model must lower the BIC by more than this
    explained_ratio: float = 2.5            # ... and is tried only while the residual rms exceeds this × the noise
    dynamic_hz: float | None = None         # None: 0.45 × the IMU rate
    step_s: float | None = None             # None: the IMU period / oversample (module docstring)
    starts: int = 3

    def validate(self) -> None:
        """Raise FieldError naming the bad setting and its range."""
        lo, hi = self.speed_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise FieldError('speed_range', f'must be 0 < low < high m/s, got {lo:g},{hi:g}')
        if self.band_hz is not None and not (math.isfinite(self.band_hz) and self.band_hz > 0):
            raise FieldError('band_hz', f'must be > 0 Hz, got {self.band_hz}')
        if not 1 <= self.max_vehicles <= 4:
            raise FieldError('max_vehicles', f'must be in [1, 4], got {self.max_vehicles}')
        if self.max_groups not in (1, 2):
            raise FieldError('max_groups', f'must be 1 or 2, got {self.max_groups}')
        s_lo, s_hi = self.spacing_range
        if not (math.isfinite(s_lo) and math.isfinite(s_hi) and 0 < s_lo < s_hi):
            raise FieldError('spacing_range', f'must be 0 < low < high m, got {s_lo:g},{s_hi:g}')
        if not (math.isfinite(self.min_mass_kg) and self.min_mass_kg >= 0):
            raise FieldError('min_mass_kg', f'must be ≥ 0 kg, got {self.min_mass_kg}')
        if self.step_s is not None and not (math.isfinite(self.step_s) and self.step_s > 0):
            raise FieldError('step_s', f'must be > 0 s, got {self.step_s}')
        if self.dynamic_hz is not None and not self.dynamic_hz >= 0:      # inf: every mode dynamic
            raise FieldError('dynamic_hz', f'must be ≥ 0 Hz (inf: every mode), got {self.dynamic_hz}')


@dataclass
class VehicleLoad:
    """One identified vehicle (times s on the window's base, masses kg). ``sigma`` holds the 1σ of each."""

    direction: int
    t_enter_s: float
    speed_m_s: float
    spacing_m: float                  # between the two groups (NaN: one group)
    group_masses_kg: tuple[float, ...]
    lane_y_m: float
    sigma: dict[str, float] = field(default_factory=dict)

    @property
    def mass_kg(self) -> float:
        """Gross mass, kg."""
        return float(sum(self.group_masses_kg))

    @property
    def groups(self) -> int:
        """Number of axle groups resolved."""
        return len(self.group_masses_kg)


@dataclass
class TrafficFit:
    """The model chosen for one event window: its vehicles, misfit and information criterion."""

    vehicles: list[VehicleLoad]
    sse: float
    bic: float
    n_eff: float
    t: np.ndarray = field(repr=False)
    measured: np.ndarray = field(repr=False)
    fitted: np.ndarray = field(repr=False)
    evaluations: int = 0
    candidates: list[tuple[str, float]] = field(default_factory=list)   # (model, BIC) tried


class MovingLoadModel:
    """Filtered deck accelerations at the sensors per tonne-force moving over the deck (module docstring).

    ``bridge`` a ModalBasis; ``points`` (n_sensors, 2) sensor x, y (m); ``sos`` the fit filter at
    ``rate_hz``; ``step_s`` / ``dynamic_hz`` the model's step and the highest mode integrated dynamically.
    """

    def __init__(self, bridge: Any, deck_length: float, points: np.ndarray, rate_hz: float, band_hz: float,
                 gravity: float, step_s: float, dynamic_hz: float) -> None:
        self.rate_hz = float(rate_hz)
        self.deck_length = float(deck_length)
        self.band_hz = min(float(band_hz), 0.45 * self.rate_hz)
        self.sos = signal.butter(BAND_ORDER, self.band_hz, fs=self.rate_hz, output='sos')
        self._sos_fine = signal.butter(BAND_ORDER, self.band_hz, fs=1.0 / step_s, output='sos')
        # the fit's grid: every ``decimation``-th sample, still ≥ FIT_GRID × the band (the filtered data and
        # model hold nothing above the band's roll-off)
        self.decimation = max(1, int(self.rate_hz // (FIT_GRID * self.band_hz)))
        self.step_s = float(step_s)
        self.gravity = float(gravity)
        f = bridge.frequencies_hz
        self.dynamic = bridge.select(np.flatnonzero(f <= dynamic_hz)) if np.any(f <= dynamic_hz) else None
        quasi = np.flatnonzero(f > dynamic_hz)
        self.quasi = bridge.select(quasi) if quasi.size else None
        pts = np.asarray(points, float).reshape(-1, 2)
        self.points = pts
        self._phi_dyn = None if self.dynamic is None else self.dynamic.shapes.values(pts[:, 0], pts[:, 1])
        self._phi_qs = None if self.quasi is None else self.quasi.shapes.values(pts[:, 0], pts[:, 1])
        self._cache: dict[tuple[float, int, float], list[LocalCubic]] = {}
        self._tables: dict[float, tuple[np.ndarray, list[np.ndarray]]] = {}
        self.simulations = 0

    def _loads(self, x: np.ndarray, y: float) -> list[np.ndarray]:
        """Per basis (dynamic, quasi-static) the modal loads (n, m) of a tonne-force at deck points ``x``,
        interpolated linearly in a table of the shapes every ``TABLE_DX`` m (built once per lane)."""
        if y not in self._tables:
            grid = np.linspace(0.0, self.deck_length, int(math.ceil(self.deck_length / TABLE_DX)) + 1)
            weight = -TONNE_FORCE * self.gravity
            self._tables[y] = (grid, [None if b is None else b.shapes.values(grid, y) * (weight * b.dmx**2)
                                      for b in (self.dynamic, self.quasi)])
        grid, tables = self._tables[y]
        return [None if tab is None else np.column_stack([np.interp(x, grid, tab[:, r]) for r in range(tab.shape[1])])
                for tab in tables]

    @property
    def n_sensors(self) -> int:
        """Number of sensors."""
        return self.points.shape[0]

    def crossing_s(self, speed: float) -> float:
        """Time a single load takes over the deck, s."""
        return self.deck_length / speed

    def unit(self, speed: float, direction: int, y: float, duration_s: float) -> list[LocalCubic]:
        """Per sensor the filtered acceleration (m/s², up) per tonne-force entering at t = 0, cubic in t. The
        filter is the fit's low-pass designed at the model's step (the same analog prototype as ``sos`` at
        the IMU rate: they differ by O((f/fs)²), 1e-4 in the band), applied once: filtering and shifting
        in time commute, so every entry time and group offset is an evaluation of this one curve."""
        key = (round(float(speed), 9), int(direction), round(float(y), 6))
        cached = self._cache.get(key)
        if cached is not None and cached[0].duration >= duration_s:
            return cached
        from vbi_twin.analysis.synth import modal_response
        h = self.step_s
        n = int(math.ceil(duration_s / h)) + 2
        t = np.arange(n) * h
        travelled = speed * t
        on = travelled <= self.deck_length
        x = np.where(direction > 0, travelled, self.deck_length - travelled)
        x = np.clip(x, 0.0, self.deck_length)
        loads = self._loads(x, y)
        filtered = np.zeros((n, self.n_sensors))
        if self.dynamic is not None:
            _, _, xidd = modal_response(self.dynamic, h, loads[0] * on[:, None])
            filtered += signal.sosfilt(self._sos_fine, xidd @ self._phi_dyn.T, axis=0)
        if self.quasi is not None:
            # static flexibility: ξ = p/ω²; the sensors' quasi-static displacement is filtered first and then
            # differentiated twice (they commute; the other order filters the slope kinks at entry and exit as
            # one-sample spikes, which put 5× the true in-band response of these modes in the test of this)
            static = (loads[1] * on[:, None] / self.quasi.omega**2) @ self._phi_qs.T
            smooth = signal.sosfilt(self._sos_fine, static, axis=0)
            filtered += np.gradient(np.gradient(smooth, h, axis=0), h, axis=0)
        self.simulations += 1
        if len(self._cache) > 512:
            self._cache.clear()
        curves = [LocalCubic(filtered[:, j], 1.0 / h) for j in range(self.n_sensors)]
        self._cache[key] = curves
        return curves

    def regressors(self, t: np.ndarray, direction: int, t_enter: float, speed: float, spacing: float | None,
                   y: float) -> np.ndarray:
        """(groups, n_sensors, n) filtered response per tonne of each group at the times ``t`` (s)."""
        offsets = [0.0] if spacing is None else [0.0, float(spacing) / speed]
        curves = self.unit(speed, direction, y, float(t[-1]) - t_enter + 1.0)
        out = np.empty((len(offsets), self.n_sensors, t.size))
        for g, off in enumerate(offsets):
            tau = t - t_enter - off
            for j, c in enumerate(curves):
                out[g, j] = c(tau)
        return out


# ------------------------------------------------------------------------------------------------ fit

@dataclass
class _Vehicle:
    direction: int
    t_enter: float
    speed: float
    spacing: float | None
    y: float

    def theta(self) -> list[float]:
        return [self.t_enter, math.log(self.speed)] + ([] if self.spacing is None else [self.spacing])

    def with_theta(self, u: Sequence[float]) -> _Vehicle:
        return _Vehicle(self.direction, float(u[0]), float(math.exp(u[1])),
                        None if self.spacing is None else float(u[2]), self.y)


def _design(model: MovingLoadModel, t: np.ndarray, vehicles: Sequence[_Vehicle]) -> np.ndarray:
    """(n_sensors·n, n_groups) regressors of every group of every vehicle."""
    cols = [g.reshape(-1) for v in vehicles
            for g in model.regressors(t, v.direction, v.t_enter, v.speed, v.spacing, v.y)]
    return np.column_stack(cols)


def _solve(x: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(forces t, residual) of the linear least squares."""
    forces, *_ = np.linalg.lstsq(x, m, rcond=None)
    return forces, m - x @ forces


class _Search:
    """The event's window, the model and the bookkeeping of one fit."""

    def __init__(self, model: MovingLoadModel, t: np.ndarray, measured: np.ndarray,
                 entry_range: tuple[float, float], settings: LoadFitSettings, lanes: Sequence[float]) -> None:
        self.model, self.t, self.measured, self.settings = model, t, measured, settings
        self.m = measured.reshape(-1)
        self.fs = 1.0 / float(t[1] - t[0])         # the fit grid's rate, Hz
        self.entry_range = entry_range
        self.lanes = tuple(lanes)
        band = model.band_hz
        self.n_eff = max(8.0, 2.0 * float(band) * (t[-1] - t[0]))
        self.evaluations = 0
        f1 = float(np.min(model.dynamic.frequencies_hz)) if model.dynamic is not None else 1.0
        lo, hi = settings.speed_range
        step = min(0.02, 1.0 / (8.0 * band * model.deck_length / lo))
        self.speeds = np.geomspace(lo, hi, int(math.ceil(math.log(hi / lo) / math.log1p(step))) + 1)
        self.f1 = f1

    # ---------------------------------------------------------------- building blocks
    def residual(self, vehicles: Sequence[_Vehicle]) -> tuple[np.ndarray, np.ndarray]:
        self.evaluations += 1
        return _solve(_design(self.model, self.t, vehicles), self.m)

    def bic(self, sse: float, n_params: int) -> float:
        n = self.n_eff
        return n * math.log(max(sse, 1e-300) / n) + n_params * math.log(n)

    def scan(self, target: np.ndarray) -> list[tuple[float, _Vehicle]]:
        """Starts for one more single-group vehicle in ``target`` (n_sensors·n): the grid of directions ×
        speeds × lanes, the entry time at every whole sample by FFT (its force ≥ 0), best local minima first."""
        fs = self.fs
        t, n = self.t, self.t.size
        meas = target.reshape(self.model.n_sensors, n)
        lo = max(0, int(math.floor((self.entry_range[0] - t[0]) * fs)))
        hi = min(n - 2, int(math.ceil((self.entry_range[1] - t[0]) * fs)))
        if hi < lo:
            return []
        lags = np.arange(lo, hi + 1)
        grid = []
        for direction in (1, -1):
            for y in self.lanes:
                for v in self.speeds:
                    template = self.model.regressors(t, direction, t[0], float(v), None, y)[0]
                    sse, amp = lag_misfits(meas, template, lags, (0.0, math.inf))
                    k = int(np.argmin(sse))
                    grid.append((float(sse[k]), direction, y, float(v), float(t[0] + lags[k] / fs), float(amp[k])))
        best: list[tuple[float, _Vehicle]] = []
        for direction in (1, -1):
            for y in self.lanes:
                rows = [g for g in grid if g[1] == direction and g[2] == y]
                values = np.array([r[0] for r in rows])
                padded = np.pad(values, 1, constant_values=np.inf)
                for b in range(values.size):
                    if values[b] <= min(padded[b], padded[b + 2]):
                        r = rows[b]
                        best.append((r[0], _Vehicle(direction, r[4], r[3], None, y)))
        best.sort(key=lambda s: s[0])
        return best

    def refine(self, vehicles: list[_Vehicle]) -> tuple[list[_Vehicle], float, Any]:
        """Least squares of every vehicle's (t_enter, log speed, spacing) with the forces projected out."""
        fs = self.fs
        sizes = [len(v.theta()) for v in vehicles]
        u0 = np.concatenate([v.theta() for v in vehicles])
        scale = np.concatenate([[1.0 / fs, 0.01] + ([0.5] if v.spacing is not None else []) for v in vehicles])
        lo_b, hi_b = [], []
        s_lo, s_hi = self.settings.spacing_range
        v_lo, v_hi = self.settings.speed_range
        for v in vehicles:
            lo_b += [self.entry_range[0] - 1.0, math.log(0.8 * v_lo)] + ([s_lo] if v.spacing is not None else [])
            hi_b += [self.entry_range[1] + 1.0, math.log(1.25 * v_hi)] + ([s_hi] if v.spacing is not None else [])
        lo_s, hi_s = np.array(lo_b) / scale, np.array(hi_b) / scale
        z0 = np.clip(u0 / scale, lo_s + 1e-9, hi_s - 1e-9)

        def unpack(z: np.ndarray) -> list[_Vehicle]:
            u, out, i = z * scale, [], 0
            for v, k in zip(vehicles, sizes, strict=True):
                out.append(v.with_theta(u[i:i + k]))
                i += k
            return out

        def fun(z: np.ndarray) -> np.ndarray:
            return self.residual(unpack(z))[1]

        sol = optimize.least_squares(fun, z0, bounds=(lo_s, hi_s), x_scale=1.0, diff_step=1e-4, method='trf',
                                     max_nfev=60 * len(z0))
        fitted = unpack(sol.x)
        return fitted, float(np.sum(sol.fun ** 2)), sol

    def grouped(self, v: _Vehicle) -> _Vehicle:
        """A one-group start as two groups ``START_SPACING`` apart about it (with ``max_groups`` 2)."""
        if self.settings.max_groups == 1:
            return v
        lo, hi = self.settings.spacing_range
        spacing = min(max(START_SPACING, lo), hi)
        return _Vehicle(v.direction, v.t_enter - 0.5 * spacing / v.speed, v.speed, spacing, v.y)


START_SPACING = 5.0     # m: the two groups' spacing a refinement starts from


def _gross(forces: np.ndarray, vehicles: Sequence[_Vehicle]) -> list[float]:
    """Each vehicle's sum of group forces (t), in the order of ``vehicles``."""
    out, col = [], 0
    for v in vehicles:
        k = 1 if v.spacing is None else 2
        out.append(float(np.sum(forces[col:col + k])))
        col += k
    return out


def _n_params(vehicles: Sequence[_Vehicle]) -> int:
    return sum(len(v.theta()) + (1 if v.spacing is None else 2) for v in vehicles)


def fit_traffic(model: MovingLoadModel, t: np.ndarray, measured: np.ndarray, entry_range: tuple[float, float],
                settings: LoadFitSettings, lanes: Sequence[float] = (0.0,), noise_rms: float | None = None
                ) -> TrafficFit:
    """Identify the vehicles of one event window: ``measured`` (n_sensors, n) filtered with ``model.sos``,
    rest level removed, on the uniform times ``t`` (s, at the model's rate); entries within ``entry_range``.

    Vehicles are added one at a time while the BIC falls by more than ``bic_margin`` and every vehicle
    weighs ≥ ``min_mass_kg``; with ``noise_rms`` (the filtered ambient level before the event), no vehicle
    is added once the residual rms is within ``explained_ratio`` × it. Each step refines every vehicle
    jointly from two kinds of starts: the current vehicles plus the best of a scan of what they leave, and
    (for two vehicles) pairs of the best single-vehicle starts of the data itself: one vehicle fitted to a
    meeting pair or a platoon absorbs both, so its residual alone can hide the second."""
    settings.validate()
    step = model.decimation
    search = _Search(model, t[::step], np.ascontiguousarray(measured[:, ::step]), entry_range, settings, lanes)
    candidates: list[tuple[str, float]] = []
    current: list[_Vehicle] = []
    sse = float(np.sum(search.m ** 2))
    bic = search.bic(sse, 0)
    candidates.append(('no vehicle', bic))
    singles = search.scan(search.m)
    for n_vehicles in range(1, settings.max_vehicles + 1):
        if current and noise_rms is not None and math.sqrt(sse / search.m.size) <= settings.explained_ratio * noise_rms:
            break
        starts = [[*current, search.grouped(v)] for _, v in
                  (search.scan(search.residual(current)[1]) if current else singles)[:settings.starts]]
        if n_vehicles == 2:          # the best single starts overall and the best two of each direction
            top = [v for _, v in singles[:PAIR_STARTS]]
            for direction in (1, -1):
                top += [v for _, v in singles if v.direction == direction and v not in top][:2]
            starts += [[search.grouped(a), search.grouped(b)] for i, a in enumerate(top) for b in top[i + 1:]
                       if abs(a.t_enter - b.t_enter) > 0.1 or a.direction != b.direction]
        best: tuple[float, list[_Vehicle]] | None = None
        for start in starts:
            trial, trial_sse, _ = search.refine(start)
            if best is None or trial_sse < best[0]:
                best = (trial_sse, trial)
        if best is None:
            break
        trial_sse, trial = best
        forces, _ = search.residual(trial)
        lightest = min(_gross(forces, trial)) * TONNE_FORCE
        trial_bic = search.bic(trial_sse, _n_params(trial))
        candidates.append((f'{n_vehicles} vehicle' + ('s' if n_vehicles > 1 else ''), trial_bic))
        if trial_bic > bic - settings.bic_margin or (current and lightest < settings.min_mass_kg):
            break
        current, sse, bic = trial, trial_sse, trial_bic
    return _finish(search, current, sse, bic, candidates)


PAIR_STARTS = 4         # the best single-vehicle starts paired as two-vehicle starts


def _finish(search: _Search, vehicles: list[_Vehicle], sse: float, bic: float,
            candidates: list[tuple[str, float]]) -> TrafficFit:
    """Forces, the full Jacobian and the sandwich covariance of every figure."""
    model, t = search.model, search.t
    shape = search.measured.shape
    if not vehicles:
        return TrafficFit([], sse, bic, search.n_eff, t, search.measured, np.zeros(shape),
                          search.evaluations, candidates)
    x = _design(model, t, vehicles)
    forces, res = _solve(x, search.m)
    # Jacobian of the prediction in (θ of every vehicle, forces): numerical in θ at fixed forces
    fs = model.rate_hz
    columns, names = [], []
    col = 0
    for i, v in enumerate(vehicles):
        k = 1 if v.spacing is None else 2
        f_i = forces[col:col + k]
        theta = v.theta()
        steps = [0.05 / fs, 1e-3] + ([0.02] if v.spacing is not None else [])
        for j, h in enumerate(steps):
            up, down = list(theta), list(theta)
            up[j] += h
            down[j] -= h
            xu = _design(model, t, [v.with_theta(up)])
            xd = _design(model, t, [v.with_theta(down)])
            columns.append((xu - xd) @ f_i / (2 * h))
            names.append((i, ('t_enter', 'log_speed', 'spacing')[j]))
        col += k
    jac = np.column_stack(columns + [x[:, c] for c in range(x.shape[1])])
    try:
        cov = sandwich_covariance(jac, res.reshape(shape))
    except np.linalg.LinAlgError:
        cov = np.full((jac.shape[1], jac.shape[1]), math.inf)
    n_theta = len(columns)
    out = []
    col = 0
    for i, v in enumerate(vehicles):
        k = 1 if v.spacing is None else 2
        idx = {name: c for c, (j, name) in enumerate(names) if j == i}
        f_idx = [n_theta + col + g for g in range(k)]
        masses = tuple(float(f) * TONNE_FORCE for f in forces[col:col + k])
        var_mass = float(np.sum(cov[np.ix_(f_idx, f_idx)])) * TONNE_FORCE ** 2
        sigma = {'t_enter_s': math.sqrt(max(cov[idx['t_enter'], idx['t_enter']], 0.0)),
                 'speed_m_s': v.speed * math.sqrt(max(cov[idx['log_speed'], idx['log_speed']], 0.0)),
                 'mass_kg': math.sqrt(max(var_mass, 0.0))}
        if v.spacing is not None:
            sigma['spacing_m'] = math.sqrt(max(cov[idx['spacing'], idx['spacing']], 0.0))
        out.append(VehicleLoad(direction=v.direction, t_enter_s=v.t_enter, speed_m_s=v.speed,
                               spacing_m=math.nan if v.spacing is None else float(v.spacing),
                               group_masses_kg=masses, lane_y_m=v.y, sigma=sigma))
        col += k
    fitted = (x @ forces).reshape(shape)
    return TrafficFit(out, float(np.sum(res ** 2)), bic, search.n_eff, t, search.measured, fitted,
                      search.evaluations, candidates)


def model_step(rate_hz: float, bridge: Any, dynamic_hz: float, max_speed: float, deck_length: float) -> float:
    """The model's step (s): the IMU period / oversample, oversample the least integer such that the highest
    dynamic mode's wavenumber (n·π/L for the n-th bending mode, from its frequency ratio) changes the load's
    phase by ≤ 0.1 rad per step at ``max_speed``."""
    f = bridge.frequencies_hz
    dyn = f[f <= dynamic_hz]
    if dyn.size == 0:
        return 1.0 / rate_hz
    order = math.sqrt(float(dyn.max()) / float(f.min()))          # n of a bending mode: f_n ≈ n² f_1
    wavenumber = max(1.0, order) * math.pi / deck_length
    oversample = max(1, int(math.ceil(wavenumber * max_speed / (0.1 * rate_hz))))
    return 1.0 / (rate_hz * oversample)


def build_model(built: Any, sensors: Sequence[str], rate_hz: float, settings: LoadFitSettings,
                band_hz: float) -> MovingLoadModel:
    """The moving-load model of a built scenario's deck for these sensors, at the bag's rate."""
    dynamic = settings.dynamic_hz if settings.dynamic_hz is not None else 0.45 * rate_hz
    step = settings.step_s if settings.step_s is not None else model_step(
        rate_hz, built.bridge, dynamic, settings.speed_range[1] * 1.25, float(built.deck_length))
    points = np.array([built.sensors[name] for name in sensors], float)
    return MovingLoadModel(built.bridge, float(built.deck_length), points, rate_hz, band_hz, float(built.gravity),
                           step, dynamic)


def default_band_hz(built: Any) -> float:
    """The fit band: BAND_FACTOR × the scenario's fundamental, Hz."""
    return BAND_FACTOR * float(np.min(built.bridge.frequencies_hz))
