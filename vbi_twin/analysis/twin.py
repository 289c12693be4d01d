"""The twin's predicted sensor signals for one scenario crossing (what bags are compared against).

Signals are the deck's dynamic vertical acceleration at each scenario IMU (m/s², z up, gravity
excluded: a REP-145 IMU reads this + g on z), the strain (m/m, tension +) at each strain gauge and the
vertical displacement (m, up) at each displacement sensor (``model.gauges``: the omitted modes' static
share included), and the first vehicle's reference position and body motion, sampled at the
simulation's t = k·dt.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vbi_twin.errors import FieldError


@dataclass(frozen=True)
class TwinSignals:
    """One simulated crossing, reduced to what an IMU bag holds (SI units, t = k·dt)."""

    scenario_name: str
    dt: float                         # s
    gravity: float                    # m/s²
    sensors: dict[str, np.ndarray]    # sensor -> (nt,) deck vertical acceleration, m/s², up, no g
    sensor_positions: dict[str, tuple[float, float]]   # sensor -> (x, y), m
    vehicle_x: np.ndarray             # (nt,) reference-point position of vehicle 0, m
    vehicle_az: np.ndarray | None     # (nt,) body bounce acceleration of vehicle 0, m/s², up, no g
    vehicle_rates: np.ndarray | None  # (nt, 3) body angular velocity (REP 103 body axes), rad/s
    vehicle_name: str = ''
    source: str = ''
    crossing_s: float | None = None   # s: the simulated crossing; later samples are the deck's free vibration
    speed_m_s: float = math.nan       # vehicle 0's speed
    gauges: dict[str, np.ndarray] = field(default_factory=dict)   # gauge -> (nt,) strain m/m | displacement m
    gauge_kinds: dict[str, str] = field(default_factory=dict)     # gauge -> 'strain' | 'displacement'

    @property
    def crossing_duration(self) -> float:
        """Length of the simulated crossing (s); the whole record when it was not continued."""
        return self.duration if self.crossing_s is None else min(self.crossing_s, self.duration)

    @property
    def n(self) -> int:
        """Number of samples."""
        return len(self.vehicle_x)

    @property
    def fs(self) -> float:
        """Sample rate, Hz."""
        return 1.0 / self.dt

    @property
    def duration(self) -> float:
        """(n - 1)·dt, s."""
        return (self.n - 1) * self.dt

    @property
    def t(self) -> np.ndarray:
        """Sample times k·dt, s."""
        return np.arange(self.n) * self.dt

    @property
    def direction_sign(self) -> float:
        """+1 when vehicle 0 drives +x (forward), −1 when it drives −x (reverse)."""
        return -1.0 if self.vehicle_x[-1] < self.vehicle_x[0] else 1.0

    def time_at_position(self, x: np.ndarray) -> np.ndarray:
        """Twin time (s) at which vehicle 0's reference point is at x (m); nan outside its travel (either
        way: +x forward, −x reverse)."""
        sign = self.direction_sign
        xs = sign * self.vehicle_x
        moving = np.concatenate([[True], np.diff(xs) > 0])
        xs_m, ts_m = xs[moving], self.t[moving]
        x = sign * np.asarray(x, dtype=float)
        out = np.interp(x, xs_m, ts_m)
        return np.where((x >= xs_m[0]) & (x <= xs_m[-1]), out, np.nan)


def load_built(scenario: str | Path, speed: float | None = None, overrides: Iterable[str] = ()) -> Any:
    """:func:`vbi_twin.scenario.load_built` (imported on first use: the numerics load with it)."""
    from vbi_twin.scenario import load_built as load
    return load(scenario, speed, list(overrides))


def at_speed(built: Any, speed: float | None) -> Any:
    """``built`` with every vehicle at ``speed`` m/s (None: ``built`` itself): the paths, the duration
    (``auto``), the step checks and the road rebuilt from the spec (``builder.with_traffic``), the bridge,
    its modes and their selection kept (a ``selection: mps`` keeps the modes selected at the scenario's
    speed). The speed is a number throughout: no override text, validated once (by ``VehiclePath``)."""
    if speed is None:
        return built
    import dataclasses

    from vbi_twin.scenario.builder import with_traffic
    scenario = built.scenario
    vehicles = tuple(dataclasses.replace(v, speed=float(speed)) for v in scenario.vehicles)
    return with_traffic(built, dataclasses.replace(scenario, vehicles=vehicles))


def simulate_built(built: Any) -> Any:
    """The crossing of ``built`` (SimulationResult) with the scenario's solver settings, without the DAF and
    field post-processing of ``scenario.run`` (what a comparison never reads)."""
    from vbi_twin.model.coupling import simulate
    sim = built.scenario.simulation
    return simulate(built.bridge, built.traffic, built.dt, built.duration, method=sim.method, tol=sim.tol,
                    max_iter=sim.max_iter, relax=sim.relax)


def crossing_signals(built: Any, tail_s: float = 0.0, free_until_s: float | None = None,
                     max_free_s: float | None = None, source: str = '') -> TwinSignals:
    """The TwinSignals of ``built``'s crossing (one simulation): ``tail_s`` (s) more simulated after the
    scenario's duration; ``free_until_s`` (s) then the deck in free vibration up to that time, at most
    ``max_free_s`` (default ``MAX_FREE_S``) beyond the crossing (:func:`continue_free`)."""
    import dataclasses

    if tail_s < 0 or not np.isfinite(tail_s):
        raise FieldError('tail', f'must be ≥ 0 s, got {tail_s}')
    extra = tail_s + (2 * float(built.dt) if free_until_s is not None else 0.0)   # + 2 steps: off the deck
    if extra > 0:
        built = dataclasses.replace(built, duration=float(built.duration) + extra)
    result = simulate_built(built)
    signals = signals_from_result(built, result, source=source)
    if free_until_s is not None:
        signals = continue_free(signals, built, result, free_until_s,
                                MAX_FREE_S if max_free_s is None else max_free_s)
    return signals


def twin_signals(scenario: str | Path, speed: float | None = None, overrides: Iterable[str] = (),
                 duration: float | None = None, tail_s: float = 0.0, free_until_s: float | None = None,
                 max_free_s: float | None = None) -> TwinSignals:
    """Build the scenario once and run its crossing (:func:`crossing_signals`): the sensor,
    vehicle-position and vehicle-IMU signals. ``duration`` (s) overrides the scenario's."""
    extra = list(overrides)
    if duration is not None:
        extra.append(f'simulation.duration={float(duration)!r}')
    built = load_built(scenario, speed, extra)
    return crossing_signals(built, tail_s, free_until_s, max_free_s, source=str(scenario))


MAX_FREE_S = 600.0      # the twin continues in free vibration at most this long after its crossing, s


def continue_free(signals: TwinSignals, built: Any, result: Any, until_s: float,
                  max_free_s: float = MAX_FREE_S) -> TwinSignals:
    """``signals`` continued to ``until_s`` (s, at most ``max_free_s`` beyond the crossing) with the deck in
    free vibration from the state the crossing left (exact PIM steps; it needs every contact off the deck or on
    a support, else ``signals`` is returned unchanged). The vehicle's signals are continued flat (position at its
    speed, body motion 0): the twin does not model the road beyond the deck."""
    from vbi_twin.model.steppers import modal_response
    end = signals.duration
    until = min(float(until_s), end + float(max_free_s))
    extra = int(np.floor((until - end) / signals.dt + 1e-9))
    bridge = built.bridge
    loaded = bridge.shapes.values(np.asarray(result.contact_x[-1], float), np.asarray(result.contact_y, float))
    if extra <= 0 or np.abs(loaded).max(initial=0.0) > 1e-9:      # a contact still loads the deck
        return signals
    xi_free, _, xidd = modal_response(bridge, signals.dt, np.zeros((extra + 1, bridge.omega.size)), result.xi[-1],
                                      result.xi_dot[-1])
    sensors = {}
    for name, (x, y) in signals.sensor_positions.items():
        phi = bridge.shapes.values(np.array([x]), y)[0]
        sensors[name] = np.concatenate([signals.sensors[name], xidd[1:] @ phi])
    gauges = {}
    if built.gauges is not None:          # no load on the deck: the modal sum alone
        free = xi_free[1:] @ built.gauges.rows.T
        gauges = {name: np.concatenate([signals.gauges[name], free[:, j]])
                  for j, name in enumerate(built.gauges.names)}
    velocity = float(built.traffic.paths[0].sign * built.traffic.paths[0].speed)     # dx/dt, m/s
    x_more = signals.vehicle_x[-1] + velocity * signals.dt * np.arange(1, extra + 1)
    pad = np.zeros(extra)
    from dataclasses import replace
    return replace(signals, sensors=sensors, gauges=gauges, vehicle_x=np.concatenate([signals.vehicle_x, x_more]),
                   vehicle_az=None if signals.vehicle_az is None else np.concatenate([signals.vehicle_az, pad]),
                   vehicle_rates=None if signals.vehicle_rates is None
                   else np.vstack([signals.vehicle_rates, np.zeros((extra, 3))]), crossing_s=end)


def signals_from_result(built: Any, result: Any, source: str = '') -> TwinSignals:
    """TwinSignals from a BuiltScenario and its SimulationResult."""
    t = np.asarray(result.t, dtype=float)
    dt = float(t[1] - t[0]) if len(t) > 1 else float(built.dt)
    sensors: dict[str, np.ndarray] = {}
    positions: dict[str, tuple[float, float]] = {}
    for name, (x, y) in built.sensors.items():
        sensors[name] = np.asarray(result.acceleration(x, y))[:, 0].copy()
        positions[name] = (float(x), float(y))
    gauges, kinds = {}, {}
    if built.gauges is not None:
        values = built.gauges.history(result)
        for j, name in enumerate(built.gauges.names):
            gauges[name] = values[:, j].copy()
            kinds[name] = str(built.gauges.kind[j])
    vehicle = built.traffic.vehicles[0]
    path = built.traffic.paths[0]
    vehicle_x = np.asarray(path.position(t), dtype=float)
    vehicle_az = None
    rates = None
    dofs = getattr(vehicle, 'body_dofs', {}) or {}
    if 'bounce' in dofs:
        vehicle_az = np.asarray(result.vehicle_a)[:, dofs['bounce']].copy()
        rates = np.zeros((len(t), 3))
        vel = np.asarray(result.vehicle_v)
        if 'roll' in dofs:       # roll lifts the left side: right-hand rotation about +x
            rates[:, 0] = vel[:, dofs['roll']]
        if 'pitch' in dofs:      # pitch is nose-up positive: a negative rotation about +y (REP 103)
            rates[:, 1] = -vel[:, dofs['pitch']]
    scenario = built.scenario
    return TwinSignals(scenario_name=str(getattr(scenario, 'name', '')), dt=dt, gravity=float(built.gravity),
                       sensors=sensors, sensor_positions=positions, vehicle_x=vehicle_x, vehicle_az=vehicle_az,
                       vehicle_rates=rates, vehicle_name=str(getattr(vehicle, 'name', '')), source=source,
                       speed_m_s=float(path.speed), gauges=gauges, gauge_kinds=kinds)
