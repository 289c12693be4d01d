"""What the nodes take from a scenario: the built model objects, wheel names, kinematics per step.

Thin glue over ``vbi_twin.scenario`` and ``vbi_twin.model``: no physics is computed here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vbi_twin.model import jit
from vbi_twin.model.block_exchange import block_steps_for_latency, exchange_work
from vbi_twin.model.coupling import Traffic
from vbi_twin.scenario import BuiltScenario


def load_built(scenario: str, speed: float = 0.0, overrides: Sequence[str] = ()) -> BuiltScenario:
    """:func:`vbi_twin.scenario.load_built` for a node's parameters: ``speed`` 0 (the parameter's default)
    keeps the scenario's speeds (m/s)."""
    from vbi_twin.scenario import load_built as load
    return load(scenario, speed or None, overrides)


def wheel_names(traffic: Traffic) -> tuple[str, ...]:
    """One JointState name per contact of every vehicle, ``'<vehicle>/<contact>'`` (unique)."""
    names: list[str] = []
    vehicle_names = [v.name for v in traffic.vehicles]
    for i, vehicle in enumerate(traffic.vehicles):
        label = vehicle.name if vehicle_names.count(vehicle.name) == 1 else f'{vehicle.name}_{i}'
        names += [f'{label}/{c}' for c in vehicle.contact_names]
    return tuple(names)


@dataclass(frozen=True)
class ContactPoints:
    """Contact positions at one step: x (nc,) m along the deck, y (nc,) m lateral, speed (nc,) m/s."""

    x: np.ndarray
    y: np.ndarray
    speed: np.ndarray
    r: np.ndarray | None = None        # road elevation under each contact, m (vehicle side only)
    rd: np.ndarray | None = None       # its rate, m/s

    def columns(self) -> np.ndarray:
        """(nc, 3) array [x, y, vx] as carried by ``vehicle/wheel_positions``."""
        return np.column_stack([self.x, self.y, self.speed])


def road_input(traffic: Traffic, points: ContactPoints) -> tuple[np.ndarray, np.ndarray]:
    """Road elevation r (m) under each contact and its rate r' = slope·speed (m/s), as the engine uses."""
    r = traffic.road.elevation(points.x, points.y)
    rd = traffic.road.slope(points.x, points.y) * points.speed
    return np.asarray(r, float), np.asarray(rd, float)


def vehicle_dof_offsets(traffic: Traffic) -> list[int]:
    """Index of each vehicle's first DOF in the combined vehicle (DOFs concatenated in order)."""
    offsets, total = [], 0
    for v in traffic.vehicles:
        offsets.append(total)
        total += v.n_dof
    return offsets


def block_steps(values: dict, built: BuiltScenario) -> int:
    """Steps per bridge ⇄ vehicle round trip: ``block_steps``, or (0) the largest within ``max_latency`` (s).

    Also plans how the kernels run (``model/jit.py``) for the crossing exchanged in such blocks: the forward
    substitution is quadratic in the block, so a crossing small enough for Python step by step (the half
    vehicle: 1843 steps) took 9 s interpreted in 1501-step blocks, and its vehicle was declared lost."""
    n = int(values['block_steps'])
    n = n if n > 0 else block_steps_for_latency(built.dt, float(values['max_latency']))
    vehicle = built.traffic.combined
    jit.plan(exchange_work(built.n_steps, n, vehicle.n_contacts, built.bridge.n_modes, 2 * vehicle.n_dof))
    return n


def due_rows(first: int, n: int, decimation: int, last: int) -> list[int]:
    """Rows j (0 … n − 1) of a block from step ``first`` whose step is a multiple of ``decimation`` or at
    least ``last`` (the last output step is always published)."""
    rows = list(range(-first % decimation, n, decimation))
    tail = max(last - first, 0)
    if tail < n:
        rows = sorted(set(rows).union(range(tail, n)))
    return rows


def contact_points_block(traffic: Traffic, t: np.ndarray) -> list[ContactPoints]:
    """Contact points and the road input under them at several times (s), in one vectorised call each."""
    x, y, v = traffic.contact_kinematics(np.asarray(t, float))
    y = np.asarray(y, float)
    flat = ContactPoints(x=x.ravel(), y=np.broadcast_to(y, x.shape).ravel(), speed=v.ravel())
    r, rd = (a.reshape(x.shape) for a in road_input(traffic, flat))
    return [ContactPoints(x=x[i].copy(), y=y.copy(), speed=v[i].copy(), r=r[i].copy(), rd=rd[i].copy())
            for i in range(x.shape[0])]
