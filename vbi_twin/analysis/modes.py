"""The bridge's modes from a bag's ambient stretches (``vbi-twin bag modes``, ``calibrate --bag``, ``track``).

Public API::

    from vbi_twin.analysis.modes import ModesOptions, bag_modes
    from vbi_twin.analysis.twin import load_built

    report = bag_modes('field_record', load_built('config/ss25_sprung_mass.yaml'))
    for mode in report.modes:                      # ascending frequency
        print(mode.frequency_hz, mode.frequency_std_hz, mode.damping_ratio, report.twin_mode[...])

1. The deck IMUs are read once on one uniform grid (:class:`~vbi_twin.analysis.events.BagStreams`: the
   quality checks of ``bag compare``, gravity and the constant level removed) and streamed through the
   vehicle-event detector of ``bag events`` in the same pass.
2. **The ambient stretches** are what is left once every detected event (from ``event_before_s`` before
   its onset to ``event_after_s`` after its end: the ring-down of the deck) and every gap of any sensor
   are masked out. Nothing is interpolated into the analysis: the covariances use only pairs of valid
   samples (:mod:`vbi_twin.analysis.oma`).
3. SSI-cov with its stabilisation diagram, clustered; stds from the scatter between blocks; FDD as a
   cross-check. The band runs from half the twin's fundamental to 0.45 × the rate.
4. **Pairing with the twin**: each identified mode takes the twin mode (among the scenario's selected
   modes, within ±30 % in frequency) whose shape at the sensors has the largest MAC with it; its shape's
   sign then follows the twin's.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vbi_twin.analysis.detect import DetectedEvent
from vbi_twin.analysis.events import BagStreams, detect_events
from vbi_twin.analysis.oma import OmaResult, OmaSettings, identify_modes, mac_vectors, summary_json
from vbi_twin.errors import FieldError
from vbi_twin.signals.quality import TopicQuality

TWIN_PAIR_RANGE = 0.3        # a twin mode pairs with an identified one within ±30 % in frequency
MIN_AMBIENT_S = 30.0         # shortest ambient time the modal analysis runs on, s


@dataclass(frozen=True)
class ModesOptions:
    """``bag_modes`` settings: sensors (default the scenario's), the event margins (s), detector tuning,
    the OMA settings (None: the band from the twin), gravity convention, ``allow_partial`` (damaged
    storage or gaps: use what is intact)."""

    sensors: tuple[str, ...] | None = None
    event_before_s: float = 2.0
    event_after_s: float = 5.0
    detector: Mapping[str, Any] = field(default_factory=dict)
    oma: OmaSettings | None = None
    gravity: str = 'auto'
    allow_partial: bool = False
    min_ambient_s: float = MIN_AMBIENT_S

    def validate(self) -> None:
        """FieldError naming a negative margin or a bad minimum."""
        for name in ('event_before_s', 'event_after_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value <= 3600):
                raise FieldError(name, f'must be in [0, 3600] s, got {value}')
        if not (math.isfinite(self.min_ambient_s) and self.min_ambient_s > 0):
            raise FieldError('min_ambient_s', f'must be > 0 s, got {self.min_ambient_s}')


@dataclass
class AmbientRecord:
    """The deck IMUs of a bag on one grid (m/s², up, constant level removed), which samples are ambient,
    the detected events, the quality of each topic, the first stamp (ns) and the warnings."""

    sensors: tuple[str, ...]
    rate_hz: float
    t: np.ndarray
    y: np.ndarray
    ambient: np.ndarray
    gaps: np.ndarray
    events: list[DetectedEvent]
    quality: dict[str, TopicQuality]
    start_ns: int
    synthetic: bool
    warnings: list[str]

    @property
    def ambient_s(self) -> float:
        """Ambient time used, s."""
        return float(np.count_nonzero(self.ambient)) / self.rate_hz

    @property
    def event_s(self) -> float:
        """Time masked out for vehicle events (their margins included, gaps not), s."""
        return float(np.count_nonzero(~self.ambient & ~self.gaps)) / self.rate_hz


def read_ambient(bag: str | os.PathLike[str], built: Any, opts: ModesOptions) -> AmbientRecord:
    """The bag's deck IMUs and their ambient stretches (module docstring, steps 1–2)."""
    opts.validate()
    sensors = list(opts.sensors) if opts.sensors else sorted(built.sensors)
    for name in sensors:
        if name not in built.sensors:
            raise FieldError('sensors', f'{name!r} is not a scenario sensor; scenario sensors: '
                                        f'{", ".join(sorted(built.sensors))}')
    streams = BagStreams(bag, sensors, float(built.gravity), opts.gravity, opts.allow_partial)
    times: list[np.ndarray] = []
    parts: list[np.ndarray] = []

    def keep(t: np.ndarray, values: dict[str, np.ndarray]) -> None:
        times.append(t)
        parts.append(np.vstack([values[name] for name in sensors]))

    events = detect_events(streams, opts.detector, on_block=keep)
    for name in sensors:
        streams.quality[name].refuse(opts.allow_partial, 'rerun with --allow-partial to leave the bad stretches out')
    if not times:
        raise FieldError(f'bag:{streams.topics[sensors[0]]}', 'no usable samples')
    t = np.concatenate(times)
    y = np.hstack(parts)
    gaps = streams.exclusions(0.0)(t) if streams.quality else np.zeros(t.size, bool)
    in_event = np.zeros(t.size, bool)
    for event in events:
        in_event |= (t >= event.t_start_s - opts.event_before_s) & (t <= event.t_end_s + opts.event_after_s)
    warnings = list(streams.warnings)
    warnings.extend(dict.fromkeys(str(err) for err in streams.damage))
    warnings.extend(f'{q.topic}: {q.summary()}: these samples and stretches are left out'
                    for q in streams.quality.values() if not q.intact)
    if streams.info.synthetic:
        warnings.append('bag is SYNTHETIC (labelled by vbi-twin bag synth): not a measurement')
    return AmbientRecord(tuple(sensors), streams.rate_hz, t, y, ~gaps & ~in_event, gaps, events,
                         dict(streams.quality), int(streams.t0_ns), bool(streams.info.synthetic), warnings)


def default_settings(built: Any) -> OmaSettings:
    """OMA settings for a scenario: the band from half the twin's fundamental to 0.45 × the rate."""
    return OmaSettings(f_min_hz=0.5 * float(np.min(built.bridge.frequencies_hz)))


def twin_shapes(built: Any, sensors: Sequence[str]) -> np.ndarray:
    """The twin's mode shapes at the sensors, (n_sensors, n_modes)."""
    pos = np.array([built.sensors[name] for name in sensors], float).reshape(-1, 2)
    return np.asarray(built.bridge.shapes.values(pos[:, 0], pos[:, 1]), float)


def pair_with_twin(frequency_hz: float, shape: np.ndarray, twin_hz: np.ndarray, twin_phi: np.ndarray
                   ) -> tuple[int | None, float]:
    """(twin mode index, MAC) of the twin mode within ±30 % in frequency whose shape at the sensors has
    the largest MAC with ``shape``; (None, NaN) when none is that close."""
    near = np.flatnonzero(np.abs(twin_hz / frequency_hz - 1.0) <= TWIN_PAIR_RANGE)
    if near.size == 0:
        return None, math.nan
    macs = [mac_vectors(shape, twin_phi[:, j]) for j in near]
    best = int(np.argmax(macs))
    return int(near[best]), float(macs[best])


@dataclass
class ModesReport:
    """What ``bag modes`` found: the record, the OMA result, per mode the paired twin mode (0-based or
    None) and its MAC, and the twin's frequencies (Hz)."""

    bag: str
    scenario: str
    record: AmbientRecord
    oma: OmaResult
    twin_mode: list[int | None]
    mac_twin: list[float]
    twin_hz: np.ndarray

    @property
    def modes(self) -> list[Any]:
        """The identified modes (oma.Mode), ascending frequency."""
        return self.oma.modes

    def paired(self) -> dict[int, Any]:
        """{twin mode index: identified mode} for the modes paired with the twin (the best MAC wins a tie)."""
        out: dict[int, tuple[float, Any]] = {}
        for mode, j, m in zip(self.modes, self.twin_mode, self.mac_twin, strict=True):
            if j is not None and (j not in out or m > out[j][0]):
                out[j] = (m, mode)
        return {j: v[1] for j, v in sorted(out.items())}

    def to_json(self) -> dict[str, Any]:
        """The ``bag modes --json`` object (twin modes 1-based)."""
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None
        rec = self.record
        modes = []
        for mode, j, m in zip(self.modes, self.twin_mode, self.mac_twin, strict=True):
            entry = summary_json(mode, rec.sensors)
            entry['twin_mode'] = None if j is None else j + 1
            entry['twin_frequency_hz'] = None if j is None else float(self.twin_hz[j])
            entry['mac_twin'] = num(m)
            modes.append(entry)
        return {'bag': self.bag, 'scenario': self.scenario, 'synthetic': rec.synthetic, 'rate_hz': rec.rate_hz,
                'start_ns': rec.start_ns, 'duration_s': float(rec.t.size / rec.rate_hz),
                'ambient_s': rec.ambient_s, 'events_excluded_s': rec.event_s,
                'gaps_excluded_s': float(np.count_nonzero(rec.gaps)) / rec.rate_hz,
                'events': [e.to_json() for e in rec.events], 'sensors': list(rec.sensors),
                'block_rows': self.oma.block_rows, 'blocks': self.oma.blocks, 'modes': modes,
                'quality': {q.topic: q.to_json() for q in rec.quality.values()},
                'partial': any(not q.intact for q in rec.quality.values()), 'warnings': rec.warnings}


def modes_of_record(record: AmbientRecord, built: Any, settings: OmaSettings | None = None, bag: str = '',
                    min_ambient_s: float = MIN_AMBIENT_S) -> ModesReport:
    """OMA of an :class:`AmbientRecord` and the pairing with the twin (module docstring, steps 3–4)."""
    if record.ambient_s < min_ambient_s:
        raise FieldError('bag', f'{bag}: only {record.ambient_s:.1f} s of ambient vibration once the '
                                f'{len(record.events)} vehicle event(s) and the gaps are left out; the modal '
                                f'analysis needs at least {min_ambient_s:g} s')
    settings = settings or default_settings(built)
    result = identify_modes(record.y, record.ambient, record.rate_hz, settings)
    twin_hz = np.asarray(built.bridge.frequencies_hz, float)
    phi = twin_shapes(built, record.sensors)
    pairs, macs = [], []
    for mode in result.modes:
        j, m = pair_with_twin(mode.frequency_hz, mode.shape, twin_hz, phi)
        if j is not None and float(mode.shape @ phi[:, j]) < 0:
            mode.shape = -mode.shape
        pairs.append(j)
        macs.append(m)
    return ModesReport(bag, str(built.scenario.name), record, result, pairs, macs, twin_hz)


def bag_modes(bag: str | os.PathLike[str], built: Any, opts: ModesOptions | None = None) -> ModesReport:
    """The modes of a bag's ambient stretches, paired with the twin of ``built``."""
    opts = opts or ModesOptions()
    record = read_ambient(bag, built, opts)
    return modes_of_record(record, built, opts.oma, str(bag), opts.min_ambient_s)
