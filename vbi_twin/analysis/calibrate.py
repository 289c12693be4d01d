"""Model updating: fit beam parameters to measured natural frequencies (bounded least squares).

Parameters (any subset, in this order):

- ``k_rot``: rotational stiffness of the supports (N·m/rad), fitted as log10(k_rot) in [-2, 9]; applied
  to every ``rotational_spring`` support (pinned/roller supports become rotational springs when the
  scenario has none);
- ``e_scale``: factor on every span's E, in [0.5, 2];
- ``added_mass``: non-structural mass per length on every span (kg/m), in [0, 2·ρA].

``e_scale`` and ``added_mass`` both scale all frequencies by sqrt(E/m) and cannot be told apart from
frequencies alone; fitting both is allowed but flagged.

Residuals are relative frequency errors (f_model − f_measured)/f_measured. Measured frequency i is
matched to model mode i: ``match='order'`` takes the i-th bending mode of the current model;
``match='mac'`` takes the current mode whose shape (vertical ordinates on the deck grid: centreline and
both edges) has the largest MAC with the i-th bending mode of the initial model, so a torsion or
lateral mode crossing a bending mode during the fit cannot be mistaken for it.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from vbi_twin.errors import FieldError

LOG = logging.getLogger(__name__)

PARAMS = ('k_rot', 'e_scale', 'added_mass')
PINNED_SCAN = 12            # k_rot values scanned (log-spaced over its bounds) to start a fit from pinned supports
MIN_SENSITIVITY = 1e-6      # |∂(relative frequency error)/∂parameter| below this: the parameter is not identifiable
MATCH_MODES = ('mac', 'order')
LOG10_K_BOUNDS = (-2.0, 9.0)
E_SCALE_BOUNDS = (0.5, 2.0)


class CalibrationError(FieldError):
    """Bad calibration input (``field``: the option or parameter, e.g. ``params``, ``--modes``)."""


@dataclass
class CalibrationResult:
    """Fitted values, frequencies (Hz) and relative errors (%) before and after."""

    params: tuple[str, ...]
    initial: dict[str, float]
    fitted: dict[str, float]
    targets_hz: list[float]
    before_hz: list[float]
    after_hz: list[float]
    matched_modes_before: list[int]
    matched_modes_after: list[int]
    mac_after: list[float]
    success: bool
    message: str
    nfev: int
    bending_modes: list[int] = field(default_factory=list)   # 0-based bending-mode number of each target
    warnings: list[str] = field(default_factory=list)
    mapping: dict[str, Any] = field(default_factory=dict, repr=False)
    std: dict[str, float] = field(default_factory=dict)      # σ of each fitted value (targets with σ given)
    chi2: float | None = None                                  # Σ (residual/σ)² at the fit (targets with σ)

    @property
    def errors_before_pct(self) -> list[float]:
        """100·(f_before − f_target)/f_target."""
        return [100.0 * (b - t) / t for b, t in zip(self.before_hz, self.targets_hz, strict=True)]

    @property
    def errors_after_pct(self) -> list[float]:
        """100·(f_after − f_target)/f_target."""
        return [100.0 * (a - t) / t for a, t in zip(self.after_hz, self.targets_hz, strict=True)]

    @property
    def rms_error_after_pct(self) -> float:
        """RMS of the relative errors after the fit, %."""
        return float(np.sqrt(np.mean(np.square(self.errors_after_pct))))

    def to_json(self) -> dict[str, Any]:
        """The ``calibrate --json`` object."""
        return {
            'params': list(self.params), 'initial': self.initial, 'fitted': self.fitted,
            'targets_hz': self.targets_hz, 'before_hz': self.before_hz, 'after_hz': self.after_hz,
            'errors_before_pct': self.errors_before_pct, 'errors_after_pct': self.errors_after_pct,
            'rms_error_after_pct': self.rms_error_after_pct,
            # mode numbers are 1-based in the JSON, like every other output (the attributes are 0-based)
            'matched_modes_before': [i + 1 for i in self.matched_modes_before],
            'matched_modes_after': [i + 1 for i in self.matched_modes_after],
            'mac_after': self.mac_after, 'bending_modes': [i + 1 for i in self.bending_modes], 'success': self.success,
            'message': self.message, 'nfev': self.nfev,
            'warnings': self.warnings, 'std': self.std, 'chi2': self.chi2,
        }


# ------------------------------------------------------------------------------------------------
# the model as a function of the parameters
# ------------------------------------------------------------------------------------------------

def _spring_supports(bridge: dict[str, Any]) -> list[int]:
    supports = bridge.get('supports', [])
    kinds = [s if isinstance(s, str) else (s or {}).get('kind') for s in supports]
    springs = [i for i, k in enumerate(kinds) if k == 'rotational_spring']
    return springs or [i for i, k in enumerate(kinds) if k in ('pinned', 'roller')]


def apply_params(mapping: dict[str, Any], values: dict[str, float]) -> dict[str, Any]:
    """A copy of a scenario mapping with the calibration parameters set (only those fields change)."""
    data = copy.deepcopy(mapping)
    bridge = data.setdefault('bridge', {})
    if 'k_rot' in values:
        supports = bridge.get('supports', [])
        for i in _spring_supports(bridge):
            supports[i] = {'kind': 'rotational_spring', 'k_rot': float(values['k_rot'])}
    if 'e_scale' in values:
        bridge['e_scale'] = float(values['e_scale'])
    if 'added_mass' in values:
        bridge['added_mass'] = float(values['added_mass'])
    return data


def current_values(mapping: dict[str, Any], base_dir: Path) -> dict[str, float]:
    """k_rot (mean over the calibrated supports), e_scale and added_mass (first span) of a mapping."""
    from vbi_twin.scenario import scenario_from_mapping
    spec = scenario_from_mapping(mapping, base_dir).bridge
    idx = _spring_supports(mapping.get('bridge', {}))
    k = [spec.supports[i].k_rot for i in idx]
    return {'k_rot': float(np.mean(k)) if k else 0.0, 'e_scale': float(spec.e_scale),
            'added_mass': float(spec.added_mass[0]) if spec.added_mass else 0.0}


@dataclass(frozen=True)
class _Modes:
    frequencies_hz: np.ndarray
    kinds: tuple[str, ...]
    shapes: np.ndarray            # (n_modes, n_grid) vertical ordinates on the deck grid


def model_modes(mapping: dict[str, Any], base_dir: Path, n_modes: int) -> _Modes:
    """Frequencies (Hz), kinds and deck-grid shapes of the beam described by a scenario mapping."""
    from vbi_twin.model.modes import modal_analysis
    from vbi_twin.scenario import scenario_from_mapping
    from vbi_twin.scenario.builder import beam_model
    spec = scenario_from_mapping(mapping, base_dir).bridge
    if getattr(spec, 'type', '') != 'beam':
        raise CalibrationError('bridge.type', 'calibration needs a built-in FE beam (type beam), not imported modes')
    beam = beam_model(spec)
    basis = modal_analysis(beam, min(n_modes, beam.n_dof - 1))
    x = np.asarray(beam.node_x, dtype=float)
    half = spec.width / 2.0
    grid_x = np.concatenate([x, x, x])
    grid_y = np.concatenate([np.zeros_like(x), np.full_like(x, half), np.full_like(x, -half)])
    shapes = np.asarray(basis.shapes.values(grid_x, grid_y)).T
    return _Modes(np.asarray(basis.frequencies_hz, dtype=float), tuple(basis.kind), shapes)


def mac(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Modal assurance criterion matrix between the rows of a (n, g) and b (m, g): (n, m) in [0, 1]."""
    num = np.abs(a @ b.T) ** 2
    den = np.outer(np.sum(a * a, axis=1), np.sum(b * b, axis=1))
    return num / np.where(den > 0, den, 1.0)


def _bending(modes: _Modes) -> np.ndarray:
    idx = [i for i, k in enumerate(modes.kinds) if k == 'bending']
    return np.asarray(idx if idx else range(len(modes.kinds)), dtype=int)


def _match(modes: _Modes, numbers: Sequence[int], match: str, reference: np.ndarray | None
           ) -> tuple[np.ndarray, np.ndarray]:
    """(mode indices, MAC with the reference) of the modes matched to the measured frequencies, which
    are the bending modes ``numbers`` (0-based) of the initial model."""
    n = len(numbers)
    if match == 'order' or reference is None:
        bending = _bending(modes)
        if len(bending) <= max(numbers):
            raise CalibrationError('frequencies', f'bending mode {max(numbers) + 1} needed but the model has '
                                                  f'only {len(bending)} among those computed')
        idx = bending[list(numbers)]
        m = mac(reference, modes.shapes[idx]).diagonal() if reference is not None else np.ones(n)
        return idx, m
    table = mac(reference, modes.shapes)             # (n, n_modes)
    chosen: list[int] = []
    values: list[float] = []
    for i in range(n):                               # greedy unique assignment, in order
        row = table[i].copy()
        row[chosen] = -1.0
        j = int(np.argmax(row))
        chosen.append(j)
        values.append(float(table[i, j]))
    return np.asarray(chosen), np.asarray(values)


# ------------------------------------------------------------------------------------------------

def _parse_params(params: Iterable[str]) -> tuple[str, ...]:
    chosen = tuple(dict.fromkeys(p.strip() for p in params if p.strip()))
    if not chosen:
        raise CalibrationError('params', f'choose at least one of {", ".join(PARAMS)}')
    for p in chosen:
        if p not in PARAMS:
            raise CalibrationError('params', f'unknown parameter {p!r}; allowed: {", ".join(PARAMS)}')
    return tuple(p for p in PARAMS if p in chosen)


def _check_targets(targets: Sequence[float]) -> list[float]:
    values = [float(f) for f in targets]
    if not values:
        raise CalibrationError('frequencies', 'give at least one measured frequency (Hz)')
    for i, f in enumerate(values):
        if not (math.isfinite(f) and 0 < f < 1e5):
            raise CalibrationError('frequencies', f'entry {i} must be in (0, 100000) Hz, got {f}')
    if any(b <= a for a, b in zip(values, values[1:], strict=False)):
        raise CalibrationError('frequencies', f'must be strictly ascending (mode order), got {values}')
    return values


def calibrate(mapping: dict[str, Any], base_dir: str | Path, targets_hz: Sequence[float],
              params: Iterable[str] = ('k_rot',), match: str = 'mac', n_modes: int | None = None,
              mode_numbers: Sequence[int] | None = None, sigmas_hz: Sequence[float] | None = None
              ) -> CalibrationResult:
    """Fit ``params`` so the beam's bending frequencies match ``targets_hz`` (ascending, Hz).

    ``mode_numbers`` (0-based, ascending) says which bending modes the targets are (default: the first
    ones). ``mapping`` is a scenario mapping (overrides applied); the result's ``mapping`` is a copy
    with only the fitted fields changed. ``sigmas_hz``, the targets' standard deviations (e.g. from
    OMA), weight the residuals by 1/σ and give the fitted values' σ (``std``: (JᵀJ)⁻¹ of the weighted
    residuals at the fit, linearised, times χ²/dof when that exceeds 1 (the targets disagree with each
    other more than their σ say: the model's own error); k_rot's through its log) and ``chi2``.
    """
    base_dir = Path(base_dir)
    names = _parse_params(params)
    targets = _check_targets(targets_hz)
    if match not in MATCH_MODES:
        raise CalibrationError('match', f'must be one of {", ".join(MATCH_MODES)}, got {match!r}')
    warnings: list[str] = []
    if 'e_scale' in names and 'added_mass' in names:
        warnings.append('e_scale and added_mass both scale every frequency by sqrt(E/m): frequencies '
                        'cannot tell them apart, the split between them is arbitrary')
    if 'k_rot' in names and not _spring_supports(mapping.get('bridge', {})):
        raise CalibrationError('params', 'k_rot needs a rotational_spring (or pinned/roller) support; the '
                                         'scenario has only other kinds')
    numbers = list(range(len(targets))) if mode_numbers is None else [int(i) for i in mode_numbers]
    if len(numbers) != len(targets) or any(b <= a for a, b in zip(numbers, numbers[1:], strict=False)) or (
            numbers and numbers[0] < 0):
        raise CalibrationError('modes', f'need one ascending 0-based bending-mode number per frequency, '
                                        f'got {numbers} for {len(targets)} frequencies')
    count = n_modes or min(60, 3 * (max(numbers) + 1) + 8)
    initial = current_values(mapping, base_dir)
    pinned = 'k_rot' in names and initial['k_rot'] <= 0     # pinned/roller supports: no stiffness to start from
    if pinned:
        initial['k_rot'] = 1.0
    spec_rho_a = _rho_a(mapping, base_dir)
    lower, upper, x0 = [], [], []
    for p in names:
        if p == 'k_rot':
            lower.append(LOG10_K_BOUNDS[0])
            upper.append(LOG10_K_BOUNDS[1])
            x0.append(float(np.clip(math.log10(initial['k_rot']), *LOG10_K_BOUNDS)))
        elif p == 'e_scale':
            lower.append(E_SCALE_BOUNDS[0])
            upper.append(E_SCALE_BOUNDS[1])
            x0.append(float(np.clip(initial['e_scale'], *E_SCALE_BOUNDS)))
        else:
            lower.append(0.0)
            upper.append(2.0 * spec_rho_a)
            x0.append(float(np.clip(initial['added_mass'], 0.0, 2.0 * spec_rho_a)))
    x0_arr = np.asarray(x0)
    # keep the start strictly inside the bounds (trf needs an interior point)
    span = np.asarray(upper) - np.asarray(lower)
    x0_arr = np.clip(x0_arr, np.asarray(lower) + 1e-6 * span, np.asarray(upper) - 1e-6 * span)

    def values_of(x: np.ndarray) -> dict[str, float]:
        out: dict[str, float] = {}
        for p, v in zip(names, x, strict=True):
            out[p] = float(10.0 ** v) if p == 'k_rot' else float(v)
        return out

    start = {p: initial[p] for p in names}
    start_mapping = apply_params(mapping, start) if 'k_rot' in names else mapping
    modes0 = model_modes(start_mapping, base_dir, count)
    bending0 = _bending(modes0)
    if len(bending0) <= max(numbers):
        raise CalibrationError('frequencies', f'bending mode {max(numbers) + 1} needed but the model has only '
                                              f'{len(bending0)} bending modes among its first {count}')
    ref_idx = bending0[numbers]
    reference = modes0.shapes[ref_idx] if match == 'mac' else None
    before = modes0.frequencies_hz[ref_idx]
    target_arr = np.asarray(targets)
    weight = np.ones(len(targets))
    if sigmas_hz is not None:
        sig = np.asarray([float(v) for v in sigmas_hz])
        if sig.shape != target_arr.shape or not np.all(np.isfinite(sig) & (sig > 0)):
            raise CalibrationError('sigmas', f'need one finite σ > 0 Hz per frequency, got {list(sig)}')
        weight = target_arr / sig                  # relative residual / relative σ

    def residuals(x: np.ndarray) -> np.ndarray:
        modes = model_modes(apply_params(mapping, values_of(x)), base_dir, count)
        idx, _ = _match(modes, numbers, match, reference)
        return weight * (modes.frequencies_hz[idx] - target_arr) / target_arr

    if pinned:     # k_rot ≈ 0 is the pinned limit, where the frequencies do not move with it: start from a scan
        k = names.index('k_rot')
        grid = np.linspace(lower[k] + 0.5, upper[k] - 0.5, PINNED_SCAN)
        costs = []
        for g in grid:
            trial = x0_arr.copy()
            trial[k] = g
            costs.append(float(np.sum(residuals(trial) ** 2)))
        x0_arr[k] = grid[int(np.argmin(costs))]
        warnings.append(f'the supports are pinned (no k_rot to start from; "initial" and "before" are the pinned '
                        f'beam): the fit starts at k_rot = {10.0 ** x0_arr[k]:.4g} N·m/rad, the best of a scan of '
                        f'{PINNED_SCAN} values over its bounds')
    fit = least_squares(residuals, x0_arr, bounds=(lower, upper), method='trf', diff_step=1e-6,
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    sensitivity = np.abs(np.asarray(fit.jac)).max(axis=0)
    flat = [p for p, s in zip(names, sensitivity, strict=True) if not s > MIN_SENSITIVITY]
    success, message = bool(fit.success), str(fit.message)
    if flat:
        success = False
        message = (f'{", ".join(flat)} not identifiable: the frequencies do not change with '
                   f'{"it" if len(flat) == 1 else "them"} at the fitted value (relative sensitivity below '
                   f'{MIN_SENSITIVITY:g}); the fit says nothing about {"it" if len(flat) == 1 else "them"}')
        warnings.append(message)
    fitted = values_of(fit.x)
    final_mapping = apply_params(mapping, fitted)
    modes1 = model_modes(final_mapping, base_dir, count)
    idx1, mac1 = _match(modes1, numbers, match, reference)
    for p, x, lo, hi in zip(names, fit.x, lower, upper, strict=True):
        if np.isclose(x, lo, rtol=0, atol=1e-6 * (hi - lo)) or np.isclose(x, hi, rtol=0, atol=1e-6 * (hi - lo)):
            warnings.append(f'{p} ended on its bound ({fitted[p]:.6g}): the data may need a parameter '
                            'this fit does not have')
    if len(targets) < len(names):
        warnings.append(f'{len(names)} parameters from {len(targets)} frequencies: under-determined')
    std: dict[str, float] = {}
    chi2 = None
    if sigmas_hz is not None:
        chi2 = float(np.sum(fit.fun ** 2))
        jac = np.atleast_2d(fit.jac)
        dof = len(targets) - len(names)
        # (JᵀJ)⁻¹, scaled by the Birge ratio χ²/dof when the targets scatter more than their σ say
        cov = np.linalg.pinv(jac.T @ jac) * (max(1.0, chi2 / dof) if dof > 0 else 1.0)
        for i, p in enumerate(names):
            sd = float(np.sqrt(max(cov[i, i], 0.0)))
            std[p] = fitted[p] * math.log(10.0) * sd if p == 'k_rot' else sd
    return CalibrationResult(
        params=names, initial=start, fitted=fitted, targets_hz=targets,
        before_hz=[float(f) for f in before], after_hz=[float(f) for f in modes1.frequencies_hz[idx1]],
        matched_modes_before=[int(i) for i in ref_idx], matched_modes_after=[int(i) for i in idx1],
        mac_after=[float(v) for v in mac1], success=success, message=message,
        nfev=int(fit.nfev), bending_modes=numbers, warnings=warnings, mapping=final_mapping, std=std, chi2=chi2)


def bending_shapes_at(mapping: dict[str, Any], base_dir: str | Path, n_modes: int, x: Sequence[float],
                      y: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(frequencies Hz, shapes at the points (n_points, n_bending)) of the model's bending modes among
    its first ``n_modes``, in order: what identified mode shapes at the sensors are paired with."""
    from vbi_twin.model.modes import modal_analysis
    from vbi_twin.scenario import scenario_from_mapping
    from vbi_twin.scenario.builder import beam_model
    spec = scenario_from_mapping(mapping, Path(base_dir)).bridge
    if getattr(spec, 'type', '') != 'beam':
        raise CalibrationError('bridge.type', 'calibration needs a built-in FE beam (type beam), not imported modes')
    beam = beam_model(spec)
    basis = modal_analysis(beam, min(n_modes, beam.n_dof - 1))
    idx = [i for i, k in enumerate(basis.kind) if k == 'bending'] or list(range(len(basis.kind)))
    phi = np.asarray(basis.shapes.values(np.asarray(x, float), np.asarray(y, float)), float)
    return np.asarray(basis.frequencies_hz, float)[idx], phi[:, idx]


def _rho_a(mapping: dict[str, Any], base_dir: Path) -> float:
    from vbi_twin.scenario import scenario_from_mapping
    spec = scenario_from_mapping(mapping, base_dir).bridge
    return float(min(s.rho * s.A for s in spec.sections))


# ------------------------------------------------------------------------------------------------
# frequencies identified from a bag
# ------------------------------------------------------------------------------------------------

@dataclass
class BagPeaks:
    """Frequencies identified in a bag: per model frequency the matched peak (Hz) or None, every peak
    found (Hz), the content checks of each IMU topic, and what was left out or damaged."""

    matched: list[float | None]
    peaks: list[float]
    quality: dict[str, Any] = field(default_factory=dict)       # topic -> quality.TopicQuality
    warnings: list[str] = field(default_factory=list)
    partial: bool = False


def bag_frequencies(bag: str | Path, model_hz: Sequence[float], tolerance: float = 0.25,
                    lowpass_hz: float | None = None, segment_s: float = 8.0,
                    after_position_m: float | None = None, allow_partial: bool = False) -> BagPeaks:
    """Natural frequencies identified in a bag's bridge IMUs (Welch PSD over all sensors).

    ``after_position_m``: use only the record after vehicle/position first reaches it (m), e.g. when the
    vehicle has left the deck, so the PSD holds the free vibration of the unloaded bridge.
    Each model frequency takes the strongest PSD peak within ±``tolerance`` (relative) of it, or None.

    Every bridge IMU topic is used, or the call fails naming it (BagQualityError, exit 2): the same
    content checks as ``bag compare`` (:mod:`vbi_twin.signals.quality`). With ``allow_partial`` a damaged
    storage is used up to the damage, and a topic with gaps or bad samples is used without them: no
    Welch segment spans a gap, and the result lists what was left out.
    """
    from vbi_twin.bags.errors import BagCorruptError, BagError, BagQualityError
    from vbi_twin.bags.reader import bag_info, iter_imu_blocks, read_positions
    from vbi_twin.bags.topics import VEHICLE_POSITION_TOPIC, bridge_imu_sensors, resolve_topic
    from vbi_twin.signals.dsp import StreamingWelch, dominant_frequencies, side_lobe_separation_hz
    from vbi_twin.signals.quality import GridStream, QualityChecker, check_positions, nominal_rate_hz
    info = bag_info(bag, verify=True)
    if info.damaged and not allow_partial:
        raise BagCorruptError(str(bag), f'truncated or corrupted: {"; ".join(info.warnings)} (rerun with '
                                        '--allow-partial to use the readable part)')
    sensors = bridge_imu_sensors(info.topics)
    if not sensors:
        raise BagError(str(bag), f'bag has no bridge/imu/<sensor> topic; it has: '
                                 f'{", ".join(sorted(info.topics)) or "(no topics)"}')
    damage: list[BagCorruptError] = []
    start_stamp: int | None = None
    position_warnings: list[str] = []
    if after_position_m is not None:
        position = resolve_topic(VEHICLE_POSITION_TOPIC, info.topics)
        stamps, xs = read_positions(bag, position, salvage=allow_partial, damage=damage)
        usable, _ = check_positions(position, stamps, xs, info.start_ns, allow_partial, position_warnings)
        from vbi_twin.model.kinematics import past_position
        beyond = np.intersect1d(np.flatnonzero(usable), past_position(xs, after_position_m))   # either way
        if beyond.size == 0:
            top = np.nanmax(xs) if np.isfinite(xs).any() else float('nan')
            raise BagError(VEHICLE_POSITION_TOPIC, f'never reaches x = {after_position_m:.4g} m (the vehicle does '
                                                   f'not leave the deck in this bag; max x = {top:.4g} m)')
        start_stamp = int(stamps[beyond[0]])
    welch: dict[str, StreamingWelch] = {}
    streams: dict[str, GridStream] = {}
    last_k: dict[str, int] = {}
    start_s = None if start_stamp is None else (start_stamp - info.start_ns) * 1e-9
    for topic, block in iter_imu_blocks(bag, sensors.values(), salvage=allow_partial, damage=damage):
        stamps = np.where(block.stamp_ns != 0, block.stamp_ns, block.log_ns)
        stream = streams.get(topic)
        if stream is None:             # the rate from the stamps (jitter, drops), the samples on its grid
            rate = nominal_rate_hz(stamps)
            if not np.isfinite(rate):
                raise BagQualityError(topic, 'need at least two distinct stamps to find its rate')
            stream = streams[topic] = GridStream(QualityChecker(topic, rate, info.start_ns))
        ks, values = stream.push(stamps, block.linear_acceleration, block.linear_acceleration[:, 2])
        if start_s is not None:
            after = ks / stream.rate_hz >= start_s
            ks, values = ks[after], values[after]
        if values.size == 0:
            continue
        est = welch.get(topic)
        if est is None:
            fs = stream.rate_hz
            used = info.duration_s - (start_s or 0.0)
            nperseg = int(max(8, min(used * fs, segment_s * fs)))
            est = welch[topic] = StreamingWelch(fs, nperseg, max(8192, nperseg))
        prev = last_k.get(topic)
        jumps = np.flatnonzero(np.diff(np.concatenate([[ks[0] - 1 if prev is None else prev], ks])) > 1)
        for i, run in enumerate(np.split(values, jumps)):
            if i > 0:
                est.break_run()                      # no Welch segment spans a gap (the grid jumps over it)
            est.update(run)
        last_k[topic] = int(ks[-1])
    result = BagPeaks([], [], partial=bool(damage or info.damaged))
    result.warnings.extend(dict.fromkeys(str(err) for err in damage))
    result.warnings.extend(position_warnings)
    result.partial = result.partial or bool(position_warnings)
    for topic in sensors.values():
        if topic not in streams:
            raise BagQualityError(topic, 'no readable samples; every bridge IMU is used or none')
        report = result.quality[topic] = streams[topic].checker.finish()
        report.refuse(allow_partial, 'rerun with --allow-partial to use the intact stretches only')
        if topic not in welch:
            raise BagQualityError(topic, 'no usable samples after the vehicle left the deck' if start_stamp
                                  else 'no usable samples')
        if not report.intact:
            result.partial = True
            result.warnings.append(f'{topic}: {report.summary()}: these samples and stretches are left out (no '
                                   'PSD segment spans a gap)')
    peaks: list[tuple[float, float]] = []        # (frequency, normalised power)
    for topic, est in welch.items():
        f, psd = est.result()
        fs = streams[topic].rate_hz
        fmax = lowpass_hz or fs / 2
        found = dominant_frequencies(f, psd, 0.5, fmax, max_peaks=12, rel_height=1e-3,
                                     min_separation_hz=side_lobe_separation_hz(fs, est.nperseg))
        top = float(psd.max()) or 1.0
        for fr in found:
            peaks.append((fr, float(np.interp(fr, f, psd)) / top))
    for fm in model_hz:
        near = [(p, fr) for fr, p in peaks if abs(fr - fm) <= tolerance * fm]
        result.matched.append(max(near)[1] if near else None)
    result.peaks = sorted(fr for fr, _ in peaks)
    return result


MIN_OMA_MAC = 0.9     # an identified mode pairs with a model bending mode only above this MAC


def oma_targets(report: Any, built: Any, mapping: dict[str, Any], base_dir: str | Path, n_modes: int
                ) -> tuple[list[int], list[Any], list[float]]:
    """(bending numbers 0-based ascending, identified modes, MACs): the modes of a ``bag modes`` report
    paired with the model's first ``n_modes`` bending modes by MAC at the sensors (within ±30 % in
    frequency, MAC ≥ ``MIN_OMA_MAC``; the best MAC wins a bending mode)."""
    from vbi_twin.analysis.modes import pair_with_twin
    sensors = report.record.sensors
    xy = np.array([built.sensors[name] for name in sensors], float).reshape(-1, 2)
    bend_hz, bend_phi = bending_shapes_at(mapping, base_dir, 3 * n_modes + 8, xy[:, 0], xy[:, 1])
    bend_hz, bend_phi = bend_hz[:n_modes], bend_phi[:, :n_modes]
    chosen: dict[int, tuple[float, Any]] = {}
    for mode in report.modes:
        j, value = pair_with_twin(mode.frequency_hz, mode.shape, bend_hz, bend_phi)
        if j is not None and value >= MIN_OMA_MAC and (j not in chosen or value > chosen[j][0]):
            chosen[j] = (value, mode)
    numbers = sorted(chosen)
    return numbers, [chosen[j][1] for j in numbers], [chosen[j][0] for j in numbers]
