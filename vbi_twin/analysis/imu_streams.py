"""A bag's IMU streams as the analyses read them: the first second of each topic (rate, rest level, log-time
offset), the gravity convention of its z axis and the header stamps (the uniform grid is signals.dsp.GridResampler).

Shared by ``bag compare`` (:mod:`vbi_twin.analysis.compare`) and ``bag events`` (:mod:`vbi_twin.analysis.events`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vbi_twin.bags.cdr import ImuBlock, SensorBlock, decode_imu_batch, decode_sensor_batch
from vbi_twin.bags.errors import BagCorruptError, BagError
from vbi_twin.bags.reader import iter_raw
from vbi_twin.bags.topics import SENSOR_KINDS, imu_topic, normalise_msgtype
from vbi_twin.signals.quality import MAX_ABS_ACCELERATION_M_S2, clock_start_ns, nominal_rate_hz

__all__ = ['PROBE_SECONDS', 'RATE_PROBE_S', 'ImuProbe', 'gravity_convention', 'imu_stamps', 'probe_imus']


@dataclass
class ImuProbe:
    """What the first second of a sensor topic says: first stamp, rate, rest level, log-time offset."""

    first_ns: int          # first header stamp
    rate_hz: float
    rest_level: float      # median z over the first second, m/s²
    log_offset_ns: int     # median (log time − header stamp): maps stamp windows to log-time filters
    rest_norm: float = 0.0                     # median |a| (all three axes) over the first second, m/s²
    head_stamps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    head_z: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)   # z over the first second


PROBE_SECONDS = 1.0      # the head whose medians decide the gravity convention, s
RATE_PROBE_S = 10.0      # the head whose stamps give the rate (quality.nominal_rate_hz), s


def imu_stamps(block: ImuBlock | SensorBlock) -> np.ndarray:
    """Header stamps, the log time where a stamp is 0 (drivers that do not stamp), ns."""
    stamps = block.stamp_ns.copy()
    zero = stamps == 0
    stamps[zero] = block.log_ns[zero]
    return stamps


def _nice_rate(rate: float) -> float:
    nearest = round(rate)
    return float(nearest) if nearest > 0 and abs(rate - nearest) < 1e-4 * rate else float(rate)


PROBE_MAX_MESSAGES = 20000


def probe_imus(bag: Path, topics: dict[str, str], salvage: bool,
               damage: list[BagCorruptError], kinds: dict[str, str] | None = None) -> dict[str, ImuProbe]:
    """First stamp, rate, rest level and log-time offset of each sensor topic (reads only the start); ``kinds``
    (name → imu | strain | displacement, default imu) the reading each carries."""
    kinds = kinds or {}
    wanted = {topic: name for name, topic in topics.items()}
    datas: dict[str, list[bytes]] = {t: [] for t in wanted}
    logs: dict[str, list[int]] = {t: [] for t in wanted}
    done: set[str] = set()
    for msg in iter_raw(bag, wanted, salvage=salvage, damage=damage):
        if msg.topic in done:
            continue
        expected = SENSOR_KINDS[kinds.get(wanted[msg.topic], 'imu')].msgtype
        if normalise_msgtype(msg.msgtype) != expected:
            raise BagError(msg.topic, f'has type {msg.msgtype}, expected {expected}')
        datas[msg.topic].append(msg.data)
        logs[msg.topic].append(msg.timestamp_ns)
        n = len(logs[msg.topic])
        if n >= PROBE_MAX_MESSAGES or (n > 2 and logs[msg.topic][-1] - logs[msg.topic][0]
                                        >= RATE_PROBE_S * 1e9):
            done.add(msg.topic)
            if len(done) == len(wanted):
                break
    out: dict[str, ImuProbe] = {}
    for topic, name in wanted.items():
        if not datas[topic]:
            raise BagError(topic, 'no readable messages')
        kind = kinds.get(name, 'imu')
        if kind == 'imu':
            block = decode_imu_batch(datas[topic], logs[topic], topic)
            vectors = block.linear_acceleration
        else:                    # a gauge: its reading as the z of a vector with no other component
            block = decode_sensor_batch(datas[topic], logs[topic], kind, topic)
            vectors = np.column_stack([np.zeros((block.value.size, 2)), block.value])
        stamps = imu_stamps(block)
        order = np.argsort(stamps, kind='stable')
        stamps, acc = stamps[order], vectors[order]
        rate = nominal_rate_hz(stamps)      # sorted: stamps out of order are the content checks' to refuse
        plausible = np.isfinite(acc).all(axis=1) & (np.abs(np.nan_to_num(acc)) <= MAX_ABS_ACCELERATION_M_S2).all(axis=1)
        if not math.isfinite(rate) or np.count_nonzero(plausible) < 2:
            raise BagError(topic, 'need at least two distinct stamps with finite values to find its rate')
        stamps, acc = stamps[plausible], acc[plausible]
        z = acc[:, 2]
        head = stamps < stamps[0] + int(PROBE_SECONDS * 1e9)
        offset = int(np.median(block.log_ns - imu_stamps(block)))
        out[name] = ImuProbe(clock_start_ns(stamps, rate), rate, float(np.median(z[head])), offset,
                             rest_norm=float(np.median(np.linalg.norm(acc[head], axis=1))),
                             head_stamps=stamps[head].copy(), head_z=z[head].copy())
    return out


MAX_TILT_DEG = 25.0     # z this far from vertical (|a| ≈ g at rest) is an error; beyond 5° a warning
WARN_TILT_DEG = 5.0


def gravity_convention(option: str, level: float, norm: float, g: float, name: str, topic: str | None = None
             ) -> tuple[float, float, str, bool, list[str]]:
    """(offset, sign, convention, auto, warnings): dynamic acceleration = sign·(z − offset).

    Errors name ``topic`` (default: the bridge IMU topic of sensor ``name``).

    ``level`` is the median z and ``norm`` the median |a| over the bag's first second. |a| tells
    "gravity removed" (|a| ≈ 0) from "z not vertical" (|a| ≈ g but z is not ±g). ``auto`` says the
    constant level is to be removed afterwards (from the rest period, else fitted against the twin).
    """
    if option == 'none':
        return 0.0, 1.0, 'none: raw z compared', False, []
    if option == 'scenario':
        return g, 1.0, f'REP 145: g = {g:g} subtracted', False, []
    tol = 0.3 * g
    if norm < tol and abs(level) < tol:
        return 0.0, 1.0, 'gravity already removed (|a| ≈ 0 at rest)', True, []
    if abs(norm - g) < tol:
        cos = min(1.0, abs(level) / norm) if norm > 0 else 0.0
        tilt = math.degrees(math.acos(cos))
        if tilt > MAX_TILT_DEG:
            raise BagError(
                topic or imu_topic(name), f'the z axis is not vertical: at rest |a| = {norm:.4g} m/s² ≈ g (gravity is '
                f'present) but z reads {level:.4g} m/s², {tilt:.0f}° from vertical; mount or rotate the IMU so '
                f'z is vertical, or force with --gravity scenario|none')
        warnings = []
        if tilt > WARN_TILT_DEG:
            warnings.append(f'sensor {name!r}: z axis tilted {tilt:.1f}° from vertical (at rest |a| = '
                            f'{norm:.4g}, z = {level:.4g} m/s²): vertical accelerations are read ×{cos:.3f}')
        if level > 0:
            return g, 1.0, 'REP 145 (+g at rest): g subtracted', True, warnings
        return -g, -1.0, 'z down (-g at rest): sign flipped, g subtracted', True, warnings
    raise BagError(topic or imu_topic(name), f'z reads {level:.3g} m/s² and |a| = {norm:.3g} m/s² at rest, '
                                             f'neither +g, -g nor 0 (g = {g:g}); is the IMU calibrated and z '
                                             'vertical? Use --gravity scenario|none to force')
