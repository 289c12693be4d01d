"""The monitor's crossing session (no rclpy): the received histories, the running DAF and the summary's DAF.

:class:`CrossingHistory` holds every step of one crossing as the monitor receives it (modal state, contact
positions and the loads the bridge applied, which steps have arrived), keeps the running DAF at the DAF
points (``max|w_dyn|`` so far, Hermite-refined, over ``max|w_sta|`` so far, the quasi-static response of the
static axle loads at the received wheel positions), and computes the end-of-crossing DAF exactly as
``vbi-twin simulate`` does (``response.point_response`` of the received histories as a ``SimulationResult``).
The rclpy node (``monitor_node``) reads messages into it and publishes what it says.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vbi_twin.model import response
from vbi_twin.model.coupling import SimulationResult


class CrossingHistory:
    """One crossing's received steps 0..n_steps and the running DAF at ``points`` (n_pts, 2) m."""

    def __init__(self, built: Any, points: np.ndarray, flex: Any, n_wheels: int) -> None:
        self.built = built
        self.dt = float(built.dt)
        self.last_step = int(built.n_steps)
        nt, m = self.last_step + 1, built.bridge.n_modes
        self.points = np.asarray(points, float)
        self.point_phi = built.bridge.shapes.values(self.points[:, 0], self.points[:, 1])     # (n_pts, m)
        self.flex = flex
        self.static_load = built.traffic.combined.static_load
        _, self.wheel_y, _ = built.traffic.contact_kinematics(np.zeros(1))
        self.xi = np.zeros((nt, m))
        self.xi_dot = np.zeros((nt, m))
        self.xi_ddot = np.zeros((nt, m))
        self.have_modal = np.zeros(nt, bool)
        self.contact_x = np.zeros((nt, n_wheels))
        self.contact_q = np.zeros((nt, n_wheels))
        self.have_loads = np.zeros(nt, bool)
        self.dyn_peak = np.zeros(len(self.points))
        self.sta_peak = np.zeros(len(self.points))
        self.running_daf = np.full(len(self.points), np.nan)
        self.last_modal_step = -1
        self.last_loads_step = -1
        self.point_history: np.ndarray | None = None

    def store(self, steps: np.ndarray, xi: np.ndarray, xi_dot: np.ndarray, xi_ddot: np.ndarray,
              contact_x: np.ndarray, contact_load: np.ndarray, loaded: np.ndarray) -> bool:
        """Consecutive steps (already checked to follow ``last_modal_step``): their state, and whether the
        vehicle's loads were applied; the running DAF over them. True if any step carried loads."""
        sl = slice(int(steps[0]), int(steps[-1]) + 1)
        self.xi[sl] = xi
        self.xi_dot[sl] = xi_dot
        self.xi_ddot[sl] = xi_ddot
        self.contact_x[sl] = contact_x
        self.contact_q[sl] = contact_load
        self.have_modal[sl] = True
        self.have_loads[sl] = loaded
        any_loads = bool(np.any(loaded))
        if any_loads:
            self.last_loads_step = max(self.last_loads_step, int(steps[loaded][-1]))
        prev = self.last_modal_step
        self.last_modal_step = int(steps[-1])
        self.update_daf(prev, self.last_modal_step)
        return any_loads

    def update_daf(self, prev: int, last: int) -> None:
        """Running peaks at the DAF points over the new steps prev+1..last (prev = -1 at the start)."""
        lo = max(prev, 0)
        sl = slice(lo, last + 1)
        t = np.arange(lo, last + 1) * self.dt
        w = self.xi[sl] @ self.point_phi.T
        wd = self.xi_dot[sl] @ self.point_phi.T
        self.dyn_peak = np.maximum(self.dyn_peak, response.refined_peak_abs(t, w, wd))
        new = np.arange(prev + 1, last + 1)
        new = new[self.have_loads[new]]
        if new.size:
            G = self.flex.at(self.contact_x[new].ravel(), np.broadcast_to(self.wheel_y, (new.size, self.wheel_y.size))
                             .ravel())                                  # (n·nc, n_pts) per unit upward force
            sta = np.einsum('snp,n->sp', G.reshape(new.size, self.wheel_y.size, -1), self.static_load)
            self.sta_peak = np.maximum(self.sta_peak, np.max(np.abs(sta), axis=0))
        self.running_daf = response.daf(self.dyn_peak, self.sta_peak)

    @property
    def steps_received(self) -> int:
        return int(self.have_modal.sum())

    @property
    def missing_steps(self) -> int:
        return int(self.last_step + 1 - self.steps_received)

    @property
    def vehicle_lost(self) -> bool:
        """The vehicle's loads stopped before the crossing's last step."""
        return bool(self.last_loads_step < self.last_step)

    def received_result(self) -> SimulationResult:
        """The received histories (steps 0..last received) as the engine's SimulationResult, so the summary
        uses ``response.point_response`` exactly as ``vbi-twin simulate`` does."""
        b = self.built
        n = max(self.last_modal_step + 1, 1)
        nc = self.contact_x.shape[1]
        x = self.contact_x[:n]
        empty = np.zeros((n, 0))
        return SimulationResult(
            t=np.arange(n) * self.dt, xi=self.xi[:n], xi_dot=self.xi_dot[:n], xi_ddot=self.xi_ddot[:n],
            vehicle_d=empty, vehicle_v=empty, vehicle_a=empty, contact_x=x, contact_y=np.asarray(self.wheel_y, float),
            contact_speed=np.zeros((n, nc)), contact_force=self.contact_q[:n], contact_deck_w=np.zeros((n, nc)),
            on_deck=b.bridge.shapes.on_deck(x.ravel()).reshape(n, nc), iterations=np.zeros(n, dtype=np.int64),
            bridge=b.bridge, traffic=b.traffic, dt=b.dt)

    def final_daf(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(max dynamic m, max static m, DAF) per point over the received crossing, as ``vbi-twin simulate``;
        keeps the points' displacement history (``point_history``) for the plot and the NPZ."""
        point = response.point_response(self.received_result(), self.flex, self.points[:, 0], self.points[:, 1])
        self.point_history = point.history
        return point.max_dynamic, point.max_static, point.daf

    def history_arrays(self, point_names: list[str]) -> dict[str, np.ndarray]:
        """The NPZ of the received histories: t, xi, xi_dot, xi_ddot, contact_x, contact_force, have_modal,
        have_loads, point_names and point_displacement (the dynamic displacement the DAF uses)."""
        n = self.last_step + 1
        return dict(t=np.arange(n) * self.dt, xi=self.xi, xi_dot=self.xi_dot, xi_ddot=self.xi_ddot,
                    contact_x=self.contact_x, contact_force=self.contact_q, have_modal=self.have_modal,
                    have_loads=self.have_loads, point_names=np.array(point_names),
                    point_displacement=self.point_history if self.point_history is not None else np.zeros((0, 0)))
