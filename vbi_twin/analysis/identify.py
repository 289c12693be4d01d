"""Identification of one vehicle crossing from deck accelerations: entry time, speed and gross mass, with
the bridge's frequency scale κ and added damping δ as nuisance parameters.

The forward model is the twin: vehicle 0 of the scenario, its masses (and so its static loads) × a mass
scale, crossing at constant speed with its front contact entering the deck at x = 0 at ``t_enter``, on the
scenario's modal basis with every frequency × κ and δ added to every damping ratio (a bridge stiffer or
softer than modelled, with other damping: real bridges never match their model), and the deck continuing
in free vibration afterwards for as long as the fit window needs. The misfit is the sum over the sensors
of the squared differences between the measured accelerations (rest level removed) and the twin's, both
through the same causal low-pass (``bag compare``'s filter), over a fixed window around the event:

1. **coarse grid**: speeds × mass scales, each mass scale one batch of the engine's batched kernel
   (``simulate_batch``); for every grid crossing the entry time is found at once over all the admissible
   whole-sample lags by FFT cross-correlation (misfit = ‖m‖² − 2·(m ⋆ τ)(ℓ) + ‖τ inside the window‖²);
   a continuation over band: first the low band (the quasi-static response: 8th-order low-pass at
   ``low_band`` × the fundamental) over the whole speed range at the scenario's mass, then the full band
   within ``bracket`` of that speed over a mass grid;
2. **fine scan**: around each of the best few local minima of the coarse grid, the speeds between its two
   grid neighbours again, spaced so that the crossing time changes by at most 1/8 of a period at the fit
   band's upper edge (a road-driven vehicle mode makes the misfit's minima far narrower in speed than the
   fundamental alone would);
3. **bridge profile**: each start moved to the best (κ, δ) of a grid (κ over ``frequency_range``, spaced
   by 1/4 cycle of the fundamental over the window; δ = 0 and a few values up to ``max_added_damping``):
   the misfit is as multimodal in κ as in speed;
4. **local refinement**: ``scipy.optimize.least_squares`` (trf, bounded) of (t_enter, speed, mass scale,
   κ, δ) from the best start, the twin re-simulated for each new (speed, mass scale, κ, δ) and evaluated
   at fractional entry times by cubic interpolation of the anti-aliased twin before filtering;
5. **uncertainty** from the curvature of the misfit: the Jacobian J of the residuals at the optimum gives
   cov = (JᵀJ)⁻¹ Ω (JᵀJ)⁻¹, with Ω the sum over frequencies of Re(Ĵᴴ S Ĵ)/n, S the residuals' cross-spectral
   matrix over the sensors (:func:`sandwich_covariance`). The residuals are far from
   white (filtered noise, and the narrow-band ambient vibration at the bridge's own frequencies, common
   to all sensors), so s²(JᵀJ)⁻¹ would be several times too small. The σ of (t_enter, speed, mass) are
   marginal over κ and δ.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy import optimize, signal

from vbi_twin.analysis.synth import scaled_vehicle, vehicle_mass_kg
from vbi_twin.errors import FieldError
from vbi_twin.signals.dsp import PairStatistics, antialias


@dataclass(frozen=True)
class FitSettings:
    """Search ranges: speeds (m/s) and mass scales (−); ``n_speeds`` grid speeds, geometric (None: fine
    enough that the crossing time changes by at most 1/8 of the fundamental period between neighbours,
    at most ``max_speeds``); ``starts`` local minima of the grid are scanned again between their grid
    neighbours on a fine grid (the crossing time changing by at most 1/8 of a period at ``band_hz``, the fit
    band's upper edge, Hz; None: half the sample rate) and refined (the lowest misfit wins). The fine scan
    matters where the response carries frequencies far above the fundamental (a vehicle mode driven by the
    road): the misfit then has minima 1/(f·crossing time) apart in relative speed, too narrow for the coarse
    grid to land in the right one."""

    speed_range: tuple[float, float]
    mass_range: tuple[float, float] = (0.5, 2.0)
    n_speeds: int | None = None
    max_speeds: int = 240
    starts: int = 3
    tail_s: float = 5.0          # metrics: the crossing and this long after it, s
    band_hz: float | None = None
    max_fine_speeds: int = 64
    low_band: float | None = 0.4      # continuation's first band: low-pass at this × the fundamental (None: off)
    mass_step: float | None = None    # relative step of the full band's mass grid (None: from the vehicle)
    mass_cycles: float = 0.5          # ... neighbours: the vehicle fundamental's phase over the crossing differs by
    bracket: float = 0.02             # the full band's speeds: within ± this (relative) of the low band's
    frequency_range: tuple[float, float] | None = (0.9, 1.1)   # bridge frequency scale κ fitted (None: κ = 1)
    max_added_damping: float = 0.05   # ... with δ added to every damping ratio, up to this

    def validate(self) -> None:
        """Raise FieldError naming the bad range."""
        for name, (lo, hi) in (('speed_range', self.speed_range), ('mass_range', self.mass_range)):
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise FieldError(name, f'must be 0 < low ≤ high, got {lo:g},{hi:g}')
        if self.mass_range[1] > 100:
            raise FieldError('mass_range', f'must stay ≤ 100 × the scenario vehicle, got {self.mass_range[1]:g}')
        if self.n_speeds is not None and not 1 <= self.n_speeds <= 1000:
            raise FieldError('n_speeds', f'must be in [1, 1000], got {self.n_speeds}')
        if not 1 <= self.max_speeds <= 1000:
            raise FieldError('max_speeds', f'must be in [1, 1000], got {self.max_speeds}')
        if not 1 <= self.starts <= 10:
            raise FieldError('starts', f'must be in [1, 10], got {self.starts}')
        if self.band_hz is not None and not (math.isfinite(self.band_hz) and self.band_hz > 0):
            raise FieldError('band_hz', f'must be > 0 Hz, got {self.band_hz}')
        if not 1 <= self.max_fine_speeds <= 1000:
            raise FieldError('max_fine_speeds', f'must be in [1, 1000], got {self.max_fine_speeds}')
        if not (math.isfinite(self.tail_s) and self.tail_s >= 0):
            raise FieldError('tail_s', f'must be ≥ 0 s, got {self.tail_s}')
        if self.low_band is not None and not (math.isfinite(self.low_band) and 0 < self.low_band <= 10):
            raise FieldError('low_band', f'must be in (0, 10] × the fundamental, or None, got {self.low_band}')
        if self.mass_step is not None and not (math.isfinite(self.mass_step) and 0.005 <= self.mass_step <= 1):
            raise FieldError('mass_step', f'must be in [0.005, 1], got {self.mass_step}')
        if not (math.isfinite(self.mass_cycles) and 0 < self.mass_cycles <= 100):
            raise FieldError('mass_cycles', f'must be in (0, 100], got {self.mass_cycles}')
        if self.frequency_range is not None:
            lo, hi = self.frequency_range
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.5 <= lo <= 1.0 <= hi <= 2.0):
                raise FieldError('frequency_range', f'must be 0.5 ≤ low ≤ 1 ≤ high ≤ 2, got {lo:g},{hi:g}')
        if not (math.isfinite(self.max_added_damping) and 0 <= self.max_added_damping <= 0.5):
            raise FieldError('max_added_damping', f'must be in [0, 0.5], got {self.max_added_damping}')
        if not (math.isfinite(self.bracket) and 0 < self.bracket < 0.5):
            raise FieldError('bracket', f'must be in (0, 0.5), got {self.bracket}')

    def speeds(self, crossing_m: float, f1_hz: float) -> np.ndarray:
        """The grid speeds (m/s) for a crossing of ``crossing_m`` m over a deck of fundamental ``f1_hz``."""
        lo, hi = self.speed_range
        if self.n_speeds is not None:
            return _geometric(lo, hi, self.n_speeds)
        step = min(0.03, lo / (8.0 * f1_hz * crossing_m))      # Δ(L/v) ≤ T1/8 at the slowest speed
        n = int(math.ceil(math.log(hi / lo) / math.log1p(step))) + 1 if hi > lo else 1
        return _geometric(lo, hi, min(n, self.max_speeds))

    def fine_speeds(self, lo: float, hi: float, crossing_m: float, rate_hz: float) -> np.ndarray:
        """Speeds (m/s) between ``lo`` and ``hi`` such that the crossing time changes by at most 1/8 of a
        period at the fit band's upper edge between neighbours (at most ``max_fine_speeds``)."""
        band = self.band_hz if self.band_hz is not None else 0.5 * rate_hz
        step = lo / (8.0 * band * crossing_m)
        n = int(math.ceil(math.log(hi / lo) / math.log1p(step))) + 1 if hi > lo else 1
        return _geometric(lo, hi, min(max(n, 3), self.max_fine_speeds))


def _geometric(lo: float, hi: float, n: int) -> np.ndarray:
    return np.array([math.sqrt(lo * hi)]) if n == 1 else np.geomspace(lo, hi, n)


class LocalCubic:
    """A signal sampled at t = k/fs (k = 0..n-1), 0 outside, evaluated by the Catmull–Rom cubic (C¹, exact
    for quadratics; local, so no spline system is solved: a fit evaluates hundreds of twin records)."""

    def __init__(self, values: np.ndarray, fs: float) -> None:
        self.fs = float(fs)
        self._v = np.concatenate([[0.0, 0.0], np.asarray(values, float), [0.0, 0.0]])   # zero beyond both ends
        self.duration = (len(values) - 1) / self.fs

    def __call__(self, t: np.ndarray) -> np.ndarray:
        x = np.asarray(t, float) * self.fs
        inside = (x >= 0.0) & (x <= self.duration * self.fs)
        out = np.zeros_like(x)
        xi = x[inside]
        i = np.floor(xi).astype(np.int64)
        u = xi - i
        v = self._v
        p0, p1, p2, p3 = v[i + 1], v[i + 2], v[i + 3], v[np.minimum(i + 4, v.size - 1)]
        out[inside] = p1 + 0.5 * u * (p2 - p0 + u * (2 * p0 - 5 * p1 + 4 * p2 - p3 + u * (3 * (p1 - p2) + p3 - p0)))
        return out


NOMINAL = (1.0, 0.0)     # bridge variant (frequency scale κ, damping ratio added δ) of the scenario itself


class CrossingModel:
    """The twin crossing of vehicle 0 of ``built`` at any speed and mass scale, sampled for a bag.

    ``sensors`` are scenario sensor names; signals are the deck acceleration (m/s², up, no g) at each,
    from the entry (t = 0: front contact at x = 0) for ``duration_s`` s.
    """

    def __init__(self, built: Any, sensors: Sequence[str], rate_hz: float, sos: np.ndarray | None,
                 duration_s: float) -> None:
        self.built = built
        self.sensors = tuple(sensors)
        self.rate_hz = float(rate_hz)
        self.sos = sos
        self.duration_s = float(duration_s)
        self.vehicle = built.traffic.vehicles[0]
        self.path = built.traffic.paths[0]
        self.nominal_mass_kg = vehicle_mass_kg(self.vehicle, float(built.gravity))
        self.length_m = float(built.deck_length + np.ptp(self.vehicle.contact_x))
        self._points = np.array([built.sensors[name] for name in self.sensors], float).reshape(-1, 2)
        self._cache: dict[tuple[float, ...], list[LocalCubic]] = {}
        self._bridges: dict[tuple[float, float], Any] = {}
        self.simulations = 0

    def bridge(self, variant: tuple[float, float] = NOMINAL) -> Any:
        """The scenario's modal basis with its frequencies × κ and δ added to every damping ratio
        (``variant`` = (κ, δ); a stiffness factor κ² on a bridge whose mass is right, and other damping)."""
        kappa, delta = float(variant[0]), float(variant[1])
        if (kappa, delta) == NOMINAL:
            return self.built.bridge
        if (kappa, delta) not in self._bridges:
            if len(self._bridges) > 64:
                self._bridges.clear()
            b = self.built.bridge
            self._bridges[kappa, delta] = replace(b, omega=b.omega * kappa, zeta=np.clip(b.zeta + delta, 0.0, None))
        return self._bridges[kappa, delta]

    def banded(self, sos: np.ndarray) -> CrossingModel:
        """The same crossings (one simulation cache) through this model's filter followed by ``sos``."""
        other = copy.copy(self)
        other.sos = sos if self.sos is None else np.vstack([self.sos, sos])
        return other

    def crossing_s(self, speed: float) -> float:
        """Time from the front contact's entry to the rear contact's exit, s."""
        return self.length_m / speed

    def traffic(self, speed: float, vehicle: Any) -> Any:
        """Traffic of one vehicle entering at t = 0 at ``speed`` m/s (front contact at x = 0)."""
        from vbi_twin.model.coupling import Traffic
        from vbi_twin.model.kinematics import VehiclePath
        path = VehiclePath(x0=-float(np.max(vehicle.contact_x)), speed=float(speed), y=self.path.y, t_start=0.0)
        return Traffic((vehicle,), (path,), self.built.traffic.road)

    def simulate(self, speeds: Sequence[float], mass_scale: float, duration_s: float | None = None,
                 variant: tuple[float, float] = NOMINAL) -> list[Any]:
        """SimulationResults at ``speeds`` (one batch of the engine's batched kernel), each until
        ``duration_s`` (default: until the vehicle has left the deck), on the bridge ``variant``."""
        from vbi_twin.model.coupling import simulate_batch
        vehicle = scaled_vehicle(self.vehicle, float(mass_scale))
        sim = self.built.scenario.simulation
        traffics = [self.traffic(v, vehicle) for v in speeds]
        durations = ([self.crossing_s(v) + 2 * self.built.dt for v in speeds] if duration_s is None
                     else [duration_s] * len(traffics))
        self.simulations += len(traffics)
        return simulate_batch(self.bridge(variant), traffics, self.built.dt, durations,
                              method=sim.method, tol=sim.tol, max_iter=sim.max_iter, relax=sim.relax)

    def _accelerations(self, result: Any, variant: tuple[float, float] = NOMINAL) -> np.ndarray:
        """(n, n_sensors) anti-aliased twin accelerations at t = k·dt from the entry: the crossing (coupled,
        until the vehicle has left), then the deck's free vibration (exact PIM steps from the state the
        vehicle left) to ``duration_s``."""
        from vbi_twin.model.steppers import modal_response
        bridge, dt = self.bridge(variant), self.built.dt
        phi = bridge.shapes.values(self._points[:, 0], self._points[:, 1])
        acc = result.xi_ddot @ phi.T
        n_total = int(math.ceil(self.duration_s / dt)) + 1
        if n_total > acc.shape[0]:
            free = np.zeros((n_total - acc.shape[0] + 1, bridge.omega.size))
            _, _, xidd = modal_response(bridge, dt, free, result.xi[-1], result.xi_dot[-1])
            acc = np.vstack([acc, xidd[1:] @ phi.T])
        return antialias(acc, 1.0 / dt, self.rate_hz)

    def signals(self, speed: float, mass_scale: float, variant: tuple[float, float] = NOMINAL) -> list[LocalCubic]:
        """Per sensor the anti-aliased twin acceleration, cubic between the twin's steps (0 before the entry),
        cached: what the refinement evaluates at fractional entry times (on the bridge ``variant``)."""
        key = (float(speed), float(mass_scale), float(variant[0]), float(variant[1]))
        if key not in self._cache:
            if len(self._cache) > 64:
                self._cache.clear()
            acc = self._accelerations(self.simulate([speed], mass_scale, variant=variant)[0], variant)
            self._cache[key] = [LocalCubic(acc[:, j], 1.0 / self.built.dt) for j in range(acc.shape[1])]
        return self._cache[key]

    def grid_signals(self, speeds: Sequence[float], mass_scale: float
                     ) -> list[list[Callable[[np.ndarray], np.ndarray]]]:
        """Per speed (one batch) and sensor the anti-aliased twin acceleration, linear between the twin's
        steps (enough for the coarse grid: the steps are 10× finer than the bag's samples)."""
        out = []
        fs = 1.0 / self.built.dt
        for result in self.simulate(speeds, mass_scale):
            acc = self._accelerations(result)
            steps = np.arange(acc.shape[0]) / fs
            out.append([functools.partial(np.interp, xp=steps, fp=acc[:, j], left=0.0, right=0.0)
                        for j in range(acc.shape[1])])
        return out

    def predicted(self, signals: Sequence[Callable[[np.ndarray], np.ndarray]], t_rel: np.ndarray) -> np.ndarray:
        """(n_sensors, n) filtered twin at times ``t_rel`` after the entry (s; 0 before it): the filter
        starts at rest at ``t_rel[0]``, which must precede the entry for the result to be exact."""
        out = np.empty((len(signals), t_rel.size))
        for j, sig in enumerate(signals):
            raw = sig(t_rel)
            out[j] = signal.sosfilt(self.sos, raw) if self.sos is not None else raw
        return out

    def daf(self, speed: float, mass_scale: float) -> float:
        """DAF (Eq. 12) at the scenario's reference point of the crossing at (speed, mass scale)."""
        from vbi_twin.model.response import point_response
        from vbi_twin.scenario import reference_point_only
        reference = reference_point_only(self.built)
        duration = self.crossing_s(speed) + self.built.dt
        result = self.simulate([speed], mass_scale, duration_s=duration)[0]
        x, y = self.built.daf_point
        return float(point_response(result, reference.static, [x], y).daf[0])


@dataclass
class CrossingFit:
    """The identified crossing: entry (s, on the window's time base), speed (m/s), mass scale (−) and
    their standard deviations, metrics per sensor over the crossing + tail, and the plot data."""

    t_enter_s: float
    speed_m_s: float
    mass_scale: float
    sigma_t_enter_s: float
    sigma_speed_m_s: float
    sigma_mass_scale: float
    correlation: dict[str, float]
    nrmse: dict[str, float]
    cost: float
    evaluations: int
    success: bool
    message: str
    t: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    measured: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), repr=False)
    fitted: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), repr=False)
    low_band: tuple[float, float] | None = None      # (entry s, speed m/s) of the continuation's first band
    frequency_scale: float = 1.0     # κ: the bridge's frequencies over the scenario's (nuisance)
    damping_added: float = 0.0       # δ: added to every damping ratio of the scenario (nuisance)


def sandwich_covariance(jac: np.ndarray, residuals: np.ndarray, smooth_bins: int = 2) -> np.ndarray:
    """Covariance of least-squares parameters with coloured, cross-correlated residuals:
    (JᵀJ)⁻¹ Ω (JᵀJ)⁻¹ with Ω = Σ_f Re(Ĵ(f)ᴴ S(f) Ĵ(f)) / n, Ĵ the DFT of the Jacobian's columns per sensor
    and S(f) the sensors' residual cross-spectral matrix (periodogram averaged over ±``smooth_bins``).
    For white residuals of variance σ² this is σ²(JᵀJ)⁻¹. ``jac`` (n_sensors·n, p), ``residuals``
    (n_sensors, n)."""
    n_s, n = residuals.shape
    p = jac.shape[1]
    nfft = 2 * n                                     # zero-padded: no circular wrap of the lags
    jf = np.fft.rfft(jac.reshape(n_s, n, p), n=nfft, axis=1)          # (n_s, nf, p)
    rf = np.fft.rfft(residuals, n=nfft, axis=1)                       # (n_s, nf)
    cross = np.einsum('af,bf->fab', rf, rf.conj()) / n                # (nf, n_s, n_s)
    if smooth_bins > 0:
        kernel = np.ones(2 * smooth_bins + 1) / (2 * smooth_bins + 1)
        cross = np.apply_along_axis(lambda x: np.convolve(x, kernel, mode='same'), 0, cross)
    weight = np.full(jf.shape[1], 2.0)                                # one-sided spectrum
    weight[0] = 1.0
    if nfft % 2 == 0:
        weight[-1] = 1.0
    omega = np.einsum('f,afp,fab,bfq->pq', weight, jf.conj(), cross, jf).real / nfft
    bread = np.linalg.inv(jac.T @ jac)
    return bread @ omega @ bread


def lag_misfits(measured: np.ndarray, template: np.ndarray, lags: np.ndarray,
                amplitude: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(misfit, amplitude) for the twin ``template`` (n_sensors, n; sample i at i/fs after its start)
    placed at each whole-sample lag of ``lags`` in ``measured`` (n_sensors, n), zero before its start:
    misfit(ℓ) = Σ (m − a·τ(· − ℓ))² = ‖m‖² − 2a·(m ⋆ τ)(ℓ) + a²‖τ inside the window‖², by FFT. ``a`` is 1, or
    with an ``amplitude`` range the best a = (m ⋆ τ)/‖τ‖² within it (a vehicle's mass scales its response)."""
    n = measured.shape[1]
    cross = np.zeros(lags.size)
    inside = np.zeros(lags.size)
    for j in range(template.shape[0]):
        cross += signal.correlate(measured[j], template[j], mode='full', method='fft')[n - 1:][lags]
        inside += np.cumsum(template[j] ** 2)[n - 1 - lags]
    if amplitude is None:
        amp = np.ones(lags.size)
    else:
        amp = np.clip(np.divide(cross, inside, out=np.zeros_like(cross), where=inside > 0), *amplitude)
    return float(np.sum(measured**2)) - 2.0 * amp * cross + amp**2 * inside, amp


def _grid_minima(grid: np.ndarray, count: int, within: float = 2.0) -> list[int]:
    """Up to ``count`` local minima of a 1-D misfit grid, lowest first, whose misfit is at most ``within`` ×
    the lowest; at least the global one."""
    padded = np.pad(grid, 1, constant_values=np.inf)
    minima = sorted((float(grid[b]), b) for b in range(grid.size) if grid[b] <= min(padded[b], padded[b + 2]))
    best = minima[0][0]
    return [b for value, b in minima[:max(1, count)] if value <= within * best or b == minima[0][1]]


LOW_BAND_ORDER = 8   # the continuation's low-pass (Butterworth): −64 dB at the fundamental from 0.4 × it

_T_OFFSET = 10.0     # the entry time's scaled parameter is 10 + samples from the grid's: never near 0, so the
                     # relative finite-difference step of least_squares is 1e-3 samples, not 0
_D_UNIT = 1e-3       # the damping nuisance's scaled parameter is 10 + δ / 0.1 %

Start = tuple[float, float, float, float, float]     # (t_enter s, speed m/s, mass scale, κ, δ)


def _unscaled(u: np.ndarray, start: Start, fs: float) -> Start:
    """(t_enter s, speed m/s, mass scale, κ, δ) from the refinement's scaled parameters (3: κ, δ as started)."""
    out = [start[0] + (u[0] - _T_OFFSET) / fs, start[1] * u[1], start[2] * u[2], start[3], start[4]]
    if u.size > 3:
        out[3], out[4] = start[3] * u[3], start[4] + (u[4] - _T_OFFSET) * _D_UNIT
    return tuple(out)        # type: ignore[return-value]


def _refine(model: CrossingModel, t: np.ndarray, measured: np.ndarray, start: Start,
            lo_abs: np.ndarray, hi_abs: np.ndarray) -> tuple[Any, Start]:
    """least_squares of (t_enter, speed, mass scale[, κ, δ]) from ``start``, within the absolute bounds
    ``lo_abs``/``hi_abs`` (3 or 5 entries: with 5 the bridge nuisance is fitted too); parameters scaled to
    O(1) (samples, ratios, 0.1 % of damping) so that one relative finite-difference step suits all."""
    fs = model.rate_hz
    t_grid, v_grid, s_grid, k_grid, d_grid = start
    p = lo_abs.size

    def residuals(u: np.ndarray) -> np.ndarray:
        t_enter, v, s, kappa, delta = _unscaled(u, start, fs)
        return (measured - model.predicted(model.signals(v, s, (kappa, delta)), t - t_enter)).ravel()

    def scaled(a: np.ndarray) -> np.ndarray:
        out = [(a[0] - t_grid) * fs + _T_OFFSET, a[1] / v_grid, a[2] / s_grid]
        if p > 3:
            out += [a[3] / k_grid, (a[4] - d_grid) / _D_UNIT + _T_OFFSET]
        return np.array(out)

    lo, hi = scaled(lo_abs), scaled(hi_abs)
    u0 = np.clip(np.array([_T_OFFSET, 1.0, 1.0, 1.0, _T_OFFSET][:p]), lo + 1e-9, hi - 1e-9)
    sol = optimize.least_squares(residuals, u0, bounds=(lo, hi), method='trf', diff_step=1e-4,
                                 x_scale=np.array([1.0, 0.01, 0.01, 0.01, 1.0][:p]), xtol=1e-10, ftol=1e-12,
                                 max_nfev=60)
    return sol, start


def _profile_frequency(model: CrossingModel, t: np.ndarray, measured: np.ndarray, lags: np.ndarray,
                       start: Start, ratio: float, settings: FitSettings) -> Start:
    """The start moved to the best bridge variant (κ, δ) of a grid: κ over ``settings.frequency_range``, δ
    over a few added damping ratios up to ``settings.max_added_damping``, at the start's speed and vehicle
    (entry lag and amplitude at once, :func:`lag_misfits`, the amplitude within ``ratio`` of the start's
    mass: the vehicle's own frequencies move with its mass, so the amplitude cannot stand in for more). The
    misfit is as multimodal in κ as in speed (the free vibration's phase over the window), so the refinement
    needs a start in the right minimum; the grid step moves the fundamental's phase by 1/4 cycle over the
    window. δ is on the grid too: without damping a damped bridge's ringing is matched by a smaller
    amplitude at a wrong κ."""
    lo, hi = settings.frequency_range          # type: ignore[misc]
    fs = model.rate_hz
    f1 = float(np.min(model.built.bridge.frequencies_hz))
    window = max(t[-1] - start[0], 1.0 / f1)
    step = 1.0 / (4.0 * f1 * window)
    n = int(math.ceil(math.log(hi / lo) / math.log1p(step))) + 1 if hi > lo else 1
    kappas = np.unique(np.append(_geometric(lo, hi, min(n, 200)), 1.0))
    deltas = damping_grid(model, settings.max_added_damping, window)
    mass_lo, mass_hi = settings.mass_range
    amplitude = (max(mass_lo, start[2] / ratio) / start[2], min(mass_hi, start[2] * ratio) / start[2])
    t_rel0 = np.arange(t.size) / fs
    best = (math.inf, start)
    for delta in deltas:
        for kappa in kappas:
            sigs = model.signals(start[1], start[2], (float(kappa), float(delta)))
            sse, amp = lag_misfits(measured, model.predicted(sigs, t_rel0), lags, amplitude)
            k = int(np.argmin(sse))
            if sse[k] < best[0]:
                best = (float(sse[k]), (t[0] + lags[k] / fs, start[1], start[2] * float(amp[k]), float(kappa),
                                        float(delta)))
    return best[1]


def damping_grid(model: CrossingModel, max_added: float, window_s: float) -> np.ndarray:
    """Added damping ratios δ for the profile: 0, then geometric up to ``max_added`` from the δ whose decay
    over the window is one e-fold at the fundamental, a factor 4 apart (the misfit is smooth in δ: the
    refinement finds it from the nearest)."""
    omega1 = float(np.min(model.built.bridge.omega))
    first = 1.0 / (omega1 * window_s)
    if max_added < first:
        return np.array([0.0] if max_added == 0 else [0.0, max_added])
    n = int(math.floor(math.log(max_added / first) / math.log(4.0))) + 1
    return np.concatenate([[0.0], first * 4.0 ** np.arange(n)])


def mass_grid(mass_range: tuple[float, float], step: float) -> tuple[np.ndarray, float]:
    """(geometric mass scales over ``mass_range`` at most ``step`` apart (relative), the amplitude ratio that
    covers half a step either side of each)."""
    lo, hi = mass_range
    n = int(math.ceil(math.log(hi / lo) / math.log1p(step))) + 1 if hi > lo else 1
    masses = _geometric(lo, hi, n) if n > 1 else np.array([lo])
    return masses, (float(masses[1] / masses[0]) ** 0.5 if n > 1 else 1.0)


def _mass_step(model: CrossingModel, settings: FitSettings, slowest: float) -> float:
    """The mass grid's relative step: given, else such that the vehicle's fundamental (on rigid ground; its
    frequency ∝ 1/√mass) shifts by ``mass_cycles`` cycles over the slowest crossing between neighbours (so the
    nearest is at most half that off), in [2 %, 50 %]; a
    vehicle without degrees of freedom (moving forces: the response is linear in the mass) needs no grid."""
    if settings.mass_step is not None:
        return settings.mass_step
    f_v = np.asarray(model.vehicle.frequencies_hz(), float)
    f_v = f_v[np.isfinite(f_v) & (f_v > 0)]
    if f_v.size == 0:
        return 1.0
    return float(np.clip(2.0 * settings.mass_cycles / (float(f_v[0]) * model.crossing_s(slowest)), 0.02, 0.5))


def _grid_starts(model: CrossingModel, t: np.ndarray, measured: np.ndarray, entry_range: tuple[float, float],
                 speeds: np.ndarray, masses: np.ndarray, ratio: float, settings: FitSettings
                 ) -> tuple[list[tuple[float, Start]], np.ndarray]:
    """(misfit, (t_enter, speed, mass scale, κ = 1, δ = 0)) of the best few minima of the grid ``speeds`` × ``masses``
    (each mass one batch; per speed and lag the best amplitude within ``ratio`` of the mass, inside the mass
    range), each scanned again on a fine speed grid between its grid neighbours, lowest first; and the lags."""
    fs = model.rate_hz
    n = t.size
    mass_lo, mass_hi = settings.mass_range
    lag_lo = max(0, int(math.floor((entry_range[0] - t[0]) * fs)))
    lag_hi = min(n - 2, int(math.ceil((entry_range[1] - t[0]) * fs)))
    if lag_hi < lag_lo:
        raise FieldError('events', f'entry range {entry_range[0]:.3f}–{entry_range[1]:.3f} s lies outside the '
                                   f'data window {t[0]:.3f}–{t[-1]:.3f} s')
    lags = np.arange(lag_lo, lag_hi + 1)
    t_rel0 = np.arange(n) / fs

    def scan(grid_speeds: np.ndarray, grid_masses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(misfit, entry time s, mass scale) at the best mass and lag of each speed."""
        sse_best = np.full(grid_speeds.size, math.inf)
        t_best = np.zeros(grid_speeds.size)
        s_best = np.ones(grid_speeds.size)
        for mass in grid_masses:
            amplitude = (max(mass_lo, mass / ratio) / mass, min(mass_hi, mass * ratio) / mass)
            for b, sigs in enumerate(model.grid_signals(grid_speeds, mass)):
                sse, amp = lag_misfits(measured, model.predicted(sigs, t_rel0), lags, amplitude)
                k = int(np.argmin(sse))
                if sse[k] < sse_best[b]:
                    sse_best[b], t_best[b], s_best[b] = sse[k], t[0] + lags[k] / fs, mass * amp[k]
        return sse_best, t_best, s_best

    grid, _, grid_s = scan(speeds, masses)
    starts = []
    for b in _grid_minima(grid, settings.starts):
        mass = masses[int(np.argmin(np.abs(np.log(masses / grid_s[b]))))]
        fine = settings.fine_speeds(float(speeds[max(b - 1, 0)]), float(speeds[min(b + 1, speeds.size - 1)]),
                                    model.length_m, fs)
        sse, t_fine, s_fine = scan(fine, np.array([mass]))
        k = int(np.argmin(sse))
        starts.append((float(sse[k]), (float(t_fine[k]), float(fine[k]), float(s_fine[k]), *NOMINAL)))
    return sorted(starts), lags


def _fit_band(model: CrossingModel, t: np.ndarray, measured: np.ndarray, entry_range: tuple[float, float],
              speeds: np.ndarray, masses: np.ndarray, ratio: float, settings: FitSettings,
              speed_bounds: tuple[float, float], nuisance: bool = False) -> CrossingFit:
    """The grid's starts (:func:`_grid_starts`), each refined (speed within ``speed_bounds``; with
    ``nuisance`` and a ``frequency_range``, the bridge's frequency scale κ and added damping δ too, each
    start first moved to its best κ), the lowest misfit kept, with its uncertainty and metrics."""
    fs = model.rate_hz
    mass_lo, mass_hi = settings.mass_range
    lo_abs = [entry_range[0] - 1.0 / fs, speed_bounds[0], 0.8 * mass_lo]
    hi_abs = [entry_range[1] + 1.0 / fs, speed_bounds[1], 1.25 * mass_hi]
    nuisance = nuisance and settings.frequency_range is not None
    if nuisance:
        lo_abs += [settings.frequency_range[0], -float(np.min(model.built.bridge.zeta))]   # type: ignore[index]
        hi_abs += [settings.frequency_range[1], settings.max_added_damping]                 # type: ignore[index]
        if hi_abs[4] <= lo_abs[4]:
            hi_abs[4] = lo_abs[4] + 1e-6
    sol = None
    starts, lags = _grid_starts(model, t, measured, entry_range, speeds, masses, ratio, settings)
    for _, start in starts:
        if nuisance:
            start = _profile_frequency(model, t, measured, lags, start, ratio, settings)
        candidate = _refine(model, t, measured, start, np.array(lo_abs), np.array(hi_abs))
        if sol is None or candidate[0].cost < sol[0].cost:
            sol = candidate
    assert sol is not None
    sol, start = sol
    t_enter, speed, scale, kappa, delta = _unscaled(sol.x, start, fs)
    v_grid, s_grid = start[1], start[2]
    res = sol.fun.reshape(measured.shape)
    try:
        sig_u = np.sqrt(np.clip(np.diag(sandwich_covariance(sol.jac, res)), 0.0, None))
    except np.linalg.LinAlgError:
        sig_u = np.full(3, math.inf)
    fitted = model.predicted(model.signals(speed, scale, (kappa, delta)), t - t_enter)
    inside = (t >= t_enter) & (t <= t_enter + model.crossing_s(speed) + settings.tail_s)
    correlation, nrmse = {}, {}
    for j, name in enumerate(model.sensors):
        stats = PairStatistics()
        stats.update(measured[j, inside], fitted[j, inside])
        correlation[name], nrmse[name] = stats.correlation, stats.nrmse
    return CrossingFit(t_enter_s=float(t_enter), speed_m_s=float(speed), mass_scale=float(scale),
                       sigma_t_enter_s=float(sig_u[0] / fs), sigma_speed_m_s=float(sig_u[1] * v_grid),
                       sigma_mass_scale=float(sig_u[2] * s_grid), correlation=correlation, nrmse=nrmse,
                       cost=float(sol.cost), evaluations=int(sol.nfev), success=bool(sol.success),
                       message=str(sol.message), t=t, measured=measured, fitted=fitted,
                       frequency_scale=float(kappa), damping_added=float(delta))


def fit_crossing(model: CrossingModel, t: np.ndarray, measured: np.ndarray, entry_range: tuple[float, float],
                 settings: FitSettings) -> CrossingFit:
    """Fit (t_enter, speed, mass scale) and the bridge nuisance (κ, δ; with ``settings.frequency_range``) to
    ``measured`` (n_sensors, n; filtered, rest level removed) on the uniform window times ``t`` (s, at the
    model's rate) with the entry in ``entry_range`` (s)."""
    settings.validate()
    fs = model.rate_hz
    f1 = float(np.min(model.built.bridge.frequencies_hz))
    speeds = settings.speeds(model.length_m, f1)
    lo, hi = settings.speed_range
    full_bounds = (0.8 * lo, 1.25 * hi)
    scale0 = np.array([float(np.clip(1.0, *settings.mass_range))])
    f_low = None if settings.low_band is None else settings.low_band * f1
    if f_low is None or f_low >= 0.45 * fs or (settings.band_hz is not None and f_low >= settings.band_hz):
        # one band: the speed grid at the scenario's mass, the amplitude standing in for the mass
        return _fit_band(model, t, measured, entry_range, speeds, scale0, math.inf, settings, full_bounds, True)
    # continuation over band: the low band (the quasi-static response) first, over the whole speed range,
    # on the grid only (its best fine-scan point) ...
    sos_low = signal.butter(LOW_BAND_ORDER, f_low, fs=fs, output='sos')
    measured_low = np.vstack([signal.sosfilt(sos_low, row) for row in measured])
    [(_, (t_low, v_low, *_)), *_], _ = _grid_starts(model.banded(sos_low), t, measured_low, entry_range, speeds,
                                                scale0, math.inf, replace(settings, band_hz=f_low))
    # ... then the full band in its bracket, over a mass grid (the vehicle's own frequencies move with its mass)
    rel = settings.bracket
    v_lo, v_hi = max(full_bounds[0], v_low * (1 - rel)), min(full_bounds[1], v_low * (1 + rel))
    half = max(0.5 * model.crossing_s(v_low) * rel, 2.0 / fs)
    entry = (max(entry_range[0], t_low - half), min(entry_range[1], t_low + half))
    if entry[1] < entry[0]:
        entry = entry_range
    bracket = replace(settings, speed_range=(v_lo, v_hi), n_speeds=None)
    masses, ratio = mass_grid(settings.mass_range, _mass_step(model, settings, v_lo))
    fit = _fit_band(model, t, measured, entry, bracket.speeds(model.length_m, f1), masses, ratio, settings,
                    (v_lo, v_hi), nuisance=True)
    fit.low_band = (t_low, v_low)
    return fit
