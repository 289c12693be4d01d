"""The ``bridge/state_batch`` layout: one PointCloud2 row per step, defined once for the bridge (which
builds it) and the monitor (which reads it).

Columns (float64, in order): ``step``, ``vehicle_loads`` (1 while the vehicle sends loads, 0 in free
vibration), ``commit_wall_s`` (the bridge's steady clock when it committed the step, s since the bridge began
running: the twin's own pace, which the monitor times the run on whatever its own scheduling),
``xi_1..m`` (m), ``xi_dot_1..m`` (m/s), ``xi_ddot_1..m`` (m/s²), ``x|<wheel>`` (contact position along the
deck, m) and ``load|<wheel>`` (contact load, N, downward on the deck). No rclpy here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StateBatchRows:
    """The columns of received rows, each (n_rows, ...) float64 (views into the rows)."""

    step: np.ndarray              # (n,) int64
    vehicle_loads: np.ndarray     # (n,) bool
    commit_wall_s: np.ndarray     # (n,) s, the bridge's steady clock at the step's commit
    xi: np.ndarray                # (n, m), m
    xi_dot: np.ndarray            # (n, m), m/s
    xi_ddot: np.ndarray           # (n, m), m/s²
    contact_x: np.ndarray         # (n, nc), m
    contact_load: np.ndarray      # (n, nc), N


class StateBatchLayout:
    """Column names and slices of a state batch for ``n_modes`` modes and the given wheels."""

    def __init__(self, n_modes: int, wheels: Sequence[str]) -> None:
        m, nc = int(n_modes), len(wheels)
        self.n_modes, self.n_wheels = m, nc
        self.columns: tuple[str, ...] = (
            ('step', 'vehicle_loads', 'commit_wall_s') + tuple(f'xi_{i}' for i in range(1, m + 1))
            + tuple(f'xi_dot_{i}' for i in range(1, m + 1)) + tuple(f'xi_ddot_{i}' for i in range(1, m + 1))
            + tuple(f'x|{w}' for w in wheels) + tuple(f'load|{w}' for w in wheels))
        self.xi = slice(3, 3 + m)
        self.xi_dot = slice(3 + m, 3 + 2 * m)
        self.xi_ddot = slice(3 + 2 * m, 3 + 3 * m)
        self.contact_x = slice(3 + 3 * m, 3 + 3 * m + nc)
        self.contact_load = slice(3 + 3 * m + nc, 3 + 3 * m + 2 * nc)

    @property
    def width(self) -> int:
        """Number of columns."""
        return len(self.columns)

    def fill(self, out: np.ndarray, step: int | np.ndarray, vehicle_loads: bool | np.ndarray, commit_wall_s: float,
             xi: np.ndarray, xi_dot: np.ndarray, xi_ddot: np.ndarray, contact_x: np.ndarray,
             contact_load: np.ndarray) -> None:
        """Write one row (``out`` 1-D) or a block of rows (``out`` (n, width), arrays (n, ...)) in place."""
        out[..., 0] = step
        out[..., 1] = np.asarray(vehicle_loads, float)
        out[..., 2] = commit_wall_s
        out[..., self.xi] = xi
        out[..., self.xi_dot] = xi_dot
        out[..., self.xi_ddot] = xi_ddot
        out[..., self.contact_x] = contact_x
        out[..., self.contact_load] = contact_load

    def split(self, rows: np.ndarray) -> StateBatchRows:
        """The named columns of received rows (n, width)."""
        return StateBatchRows(step=rows[:, 0].astype(np.int64), vehicle_loads=rows[:, 1] > 0, commit_wall_s=rows[:, 2],
                              xi=rows[:, self.xi], xi_dot=rows[:, self.xi_dot], xi_ddot=rows[:, self.xi_ddot],
                              contact_x=rows[:, self.contact_x], contact_load=rows[:, self.contact_load])
