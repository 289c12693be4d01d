"""Exact step matrices and the step-wise co-simulation API (what the ROS nodes exchange).

:class:`BridgeStepper` holds the modal PIM state and, for the next step, predicts the free deck
response under the contacts and the contact flexibility (:class:`ContactPrediction`);
:class:`VehicleStepper` solves the coupled step from that prediction and returns the contact loads
the bridge then commits. Both call the jitted pieces of :mod:`vbi_twin.model.step_kernels`, the same
ones the fused batch loop runs, so a step exchanged over topics is the arithmetic of ``simulate``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import FieldError
from . import jit
from . import step_kernels as kern
from .pim import StepMatrices, linear_load_step, modal_step_matrices
from .vehicles import VehicleModel

if TYPE_CHECKING:
    from .modes import ModalBasis

__all__ = ['BridgeStepper', 'ContactPrediction', 'VehicleStepMatrices', 'VehicleStepper', 'check_solver',
           'check_time_step', 'modal_response', 'modal_steps', 'solver_settings', 'vehicle_initial_state',
           'vehicle_step_matrices']


def check_time_step(dt: float) -> None:
    """Raise FieldError (``simulation.dt``) unless dt is a positive finite time step, s."""
    if not (np.isfinite(dt) and dt > 0):
        raise FieldError("simulation.dt", f"must be a positive time step in s, got {dt}")


def check_solver(method: str, tol: float, max_iter: int) -> None:
    """Raise FieldError naming the ``simulation`` field of a bad contact-solver setting."""
    if method not in kern.METHOD_CODES:
        raise FieldError("simulation.method", f"must be one of {sorted(kern.METHOD_CODES)}, got {method!r}")
    if not (np.isfinite(tol) and tol > 0):
        raise FieldError("simulation.tol", f"must be > 0, got {tol}")
    if int(max_iter) < 1:
        raise FieldError("simulation.max_iter", f"must be >= 1, got {max_iter}")


def solver_settings(method: str, tol: float, max_iter: int, relax: float) -> kern.SolverSettings:
    """The checked settings in the kernels' form."""
    check_solver(method, tol, max_iter)
    return kern.SolverSettings(kern.METHOD_CODES[method], float(tol), int(max_iter), float(relax))


@dataclass(frozen=True)
class VehicleStepMatrices:
    """Exact vehicle step for contact forces linear in the step: y1 = T y0 + P0 F0 + P1 F1 (y = [d, d'])."""

    T: np.ndarray      # (ns, ns)
    P0: np.ndarray     # (ns, nc) per N of F_k
    P1: np.ndarray     # (ns, nc) per N of F_{k+1}
    Minv: np.ndarray   # (nd, nd) inverse mass matrix, for accelerations


def vehicle_initial_state(vehicle: VehicleModel, r0: np.ndarray, rd0: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle state [d, d'] and dynamic contact forces F (N) at t = 0 from the road elevation r0 (m) and
    rate rd0 (m/s) under the contacts: quasi-static equilibrium on the road (the springs at their static
    compression relative to the road, docs/paper.md), following it at the road's rate:
    (K + Lᵀ k L) d = Lᵀ k r, likewise d' with r'. The deck starts undeflected."""
    r0 = np.asarray(r0, float)
    rd0 = np.asarray(rd0, float)
    nd = vehicle.n_dof
    if nd == 0:
        return np.zeros(0), np.zeros(vehicle.n_contacts)
    L, k, c = vehicle.L, vehicle.k_contact, vehicle.c_contact
    Kt = vehicle.K + L.T @ (k[:, None] * L)
    d0 = np.linalg.solve(Kt, L.T @ (k * r0))
    v0 = np.linalg.solve(Kt, L.T @ (k * rd0))
    F0 = k * (r0 - L @ d0) + c * (rd0 - L @ v0)
    return np.concatenate([d0, v0]), F0


def vehicle_step_matrices(vehicle: VehicleModel, dt: float) -> VehicleStepMatrices:
    """PIM step of the vehicle's first-order equations over dt (s), contact forces as the input."""
    nd, nc = vehicle.n_dof, vehicle.n_contacts
    if nd == 0:
        z = np.zeros((0, nc))
        return VehicleStepMatrices(np.zeros((0, 0)), z, z.copy(), np.zeros((0, 0)))
    Minv = np.linalg.inv(vehicle.M)
    H = np.zeros((2 * nd, 2 * nd))
    H[:nd, nd:] = np.eye(nd)
    H[nd:, :nd] = -Minv @ vehicle.K
    H[nd:, nd:] = -Minv @ vehicle.C
    Bin = np.zeros((2 * nd, nc))
    Bin[nd:] = Minv @ vehicle.L.T
    T, G0, G1 = linear_load_step(H, dt)
    return VehicleStepMatrices(np.ascontiguousarray(T), np.ascontiguousarray(G0 @ Bin),
                               np.ascontiguousarray(G1 @ Bin), Minv)


_MODAL_STEP_CACHE: dict[tuple[bytes, bytes, float], StepMatrices] = {}


def modal_steps(bridge: ModalBasis, dt: float) -> StepMatrices:
    """PIM step matrices of a basis (contiguous), cached by (ω, ζ, Δt): sweeps and repeated crossings
    reuse them."""
    key = (bridge.omega.tobytes(), np.asarray(bridge.zeta, float).tobytes(), float(dt))
    sm = _MODAL_STEP_CACHE.get(key)
    if sm is None:
        raw = modal_step_matrices(bridge.omega, bridge.zeta, dt)
        sm = StepMatrices(np.ascontiguousarray(raw.T), np.ascontiguousarray(raw.g0), np.ascontiguousarray(raw.g1),
                          dt)
        if len(_MODAL_STEP_CACHE) > 256:
            _MODAL_STEP_CACHE.clear()
        _MODAL_STEP_CACHE[key] = sm
    return sm


def modal_response(bridge: ModalBasis, dt: float, p: np.ndarray, xi0: np.ndarray | None = None,
                   xid0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ξ, ξ', ξ'') (n, m) of the bare deck (no vehicle) from the state (ξ0, ξ'0) at row 0 (default rest)
    under modal loads ``p`` (n, m; m/s² per unit modal coordinate, linear within each step of ``dt`` s):
    exact. The one modal propagation of the project (synthesis, identification, the estimator's load input)."""
    sm = modal_steps(bridge, dt)
    p = np.ascontiguousarray(p, dtype=float)
    m = p.shape[1]
    jit.plan(8.0 * p.size)          # a long record runs compiled
    xi, xid = np.zeros_like(p), np.zeros_like(p)
    kern.propagate_modal(sm.T, sm.g0, sm.g1, p, np.zeros(m) if xi0 is None else np.asarray(xi0, float),
                         np.zeros(m) if xid0 is None else np.asarray(xid0, float), xi, xid)
    zeta = np.asarray(bridge.zeta, float)
    xidd = p - 2 * zeta * bridge.omega * xid - bridge.omega**2 * xi
    return xi, xid, xidd


@dataclass(frozen=True)
class ContactPrediction:
    """What the bridge tells the vehicles for step k+1: the free deck response under the contacts and
    the contact flexibility over the step (m, m/s, m/N, m/(N·s)); compressive loads Q reduce w."""

    step: int
    w_free: np.ndarray     # (nc,) deck displacement under each contact if Q_{k+1} = 0
    wd_free: np.ndarray    # (nc,) its total time derivative, convective term included
    A_w: np.ndarray        # (nc, nc) ∂w/∂Q
    A_v: np.ndarray        # (nc, nc) ∂w'/∂Q


class BridgeStepper:
    """The bridge half of the co-simulation: modal PIM state advanced one exchange at a time."""

    def __init__(self, bridge: ModalBasis, dt: float) -> None:
        check_time_step(dt)
        self.bridge = bridge
        self.dt = float(dt)
        self._sm = modal_steps(bridge, dt)
        self._dmx2 = np.ascontiguousarray(bridge.dmx**2)
        m = bridge.omega.size
        self.step = 0
        self.xi = np.zeros(m)
        self.xi_dot = np.zeros(m)
        self.p = np.zeros(m)
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def initialize(self, x: np.ndarray, y: np.ndarray, Q: np.ndarray) -> None:
        """Step 0: deck at rest, loaded by compressive contact loads Q (N) at (x, y) (m)."""
        Phi = self.bridge.shapes.values(np.asarray(x, float), np.asarray(y, float))
        self.p = -self._dmx2 * (Phi.T @ np.asarray(Q, float))
        self.step = 0

    def predict(self, x: np.ndarray, y: np.ndarray, speed: np.ndarray) -> ContactPrediction:
        """Free response and contact flexibility at step k+1 for contacts at (x, y) (m) moving at
        ``speed`` (m/s)."""
        x = np.ascontiguousarray(x, dtype=float)
        y = np.ascontiguousarray(np.broadcast_to(y, x.shape), dtype=float)
        nc, m = x.size, self.xi.size
        Phi = np.ascontiguousarray(self.bridge.shapes.values(x, y)).reshape(nc, m)
        Phix = np.ascontiguousarray(self.bridge.shapes.slopes(x, y)).reshape(nc, m)
        xp, vp = np.zeros(m), np.zeros(m)
        w, wd, Aw, Av = np.zeros(nc), np.zeros(nc), np.zeros((nc, nc)), np.zeros((nc, nc))
        kern.bridge_predict(self._sm.T, self._sm.g0, self.xi, self.xi_dot, self.p, xp, vp)
        kern.contact_response(Phi, Phix, np.ascontiguousarray(speed, dtype=float), self._sm.g1, self._dmx2,
                              xp, vp, w, wd, Aw, Av)
        self._pending = (xp, vp, Phi)
        return ContactPrediction(self.step + 1, w, wd, Aw, Av)

    def commit(self, Q: np.ndarray) -> None:
        """Apply the step's compressive contact loads Q (N) and advance to step k+1."""
        if self._pending is None:
            raise RuntimeError("commit() without predict()")
        xp, vp, Phi = self._pending
        Q = np.ascontiguousarray(Q, dtype=float)
        if Q.shape != (Phi.shape[0],):
            raise ValueError(f"commit: expected {Phi.shape[0]} contact loads, got {Q.shape}")
        xi, xid, p = np.zeros_like(self.xi), np.zeros_like(self.xi), np.zeros_like(self.xi)
        kern.bridge_commit(xp, vp, self._sm.g1, self._dmx2, Phi, Q, xi, xid, p)
        self.xi, self.xi_dot, self.p = xi, xid, p
        self._pending = None
        self.step += 1

    def free_step(self) -> None:
        """Advance one step with no contact load (free vibration, e.g. when the vehicles are lost)."""
        self.predict(np.zeros(0), np.zeros(0), np.zeros(0))
        self.commit(np.zeros(0))

    @property
    def xi_ddot(self) -> np.ndarray:
        """Modal accelerations at the current step (unity-scaled coordinates, m/s²)."""
        b = self.bridge
        return self.p - 2 * b.zeta * b.omega * self.xi_dot - b.omega**2 * self.xi


class VehicleStepper:
    """The vehicle half: solves the coupled step from the bridge's prediction, in one round trip."""

    def __init__(self, vehicle: VehicleModel, dt: float, method: str = "newton", tol: float = 1e-10,
                 max_iter: int = 20, relax: float = 0.5) -> None:
        check_time_step(dt)
        self._settings = solver_settings(method, tol, max_iter, relax)
        self.vehicle = vehicle
        self._vs = vehicle_step_matrices(vehicle, dt)
        self.y = np.zeros(2 * vehicle.n_dof)
        self.F = np.zeros(vehicle.n_contacts)
        self._L = np.ascontiguousarray(vehicle.L)
        self._buf = kern.step_buffers(0, vehicle.n_contacts, 2 * vehicle.n_dof)
        self.step = 0
        self.last_iterations = 0

    def initialize(self, r: np.ndarray, rd: np.ndarray) -> np.ndarray:
        """Step 0 in quasi-static equilibrium on the road (see vehicle_initial_state); returns Q0 (N)."""
        self.y, self.F = vehicle_initial_state(self.vehicle, r, rd)
        self.step = 0
        return self.vehicle.static_load + self.F

    def solve(self, pred: ContactPrediction, r: np.ndarray, rd: np.ndarray) -> np.ndarray:
        """Contact forces for step k+1 and the vehicle advanced to it, from the road elevation r (m) and
        rate rd (m/s) under the contacts; returns the compressive loads Q (N)."""
        v, b = self.vehicle, self._buf
        kern.vehicle_predict(self._vs.T, self._vs.P0, self._vs.P1, self._L, self.y, self.F, b.yp, b.z, b.zd,
                             b.Bd, b.Bv)
        F = self.F.copy()
        it = kern.solve_contact(np.ascontiguousarray(pred.w_free, dtype=float),
                                np.ascontiguousarray(pred.wd_free, dtype=float),
                                np.ascontiguousarray(pred.A_w, dtype=float),
                                np.ascontiguousarray(pred.A_v, dtype=float),
                                b.z, b.zd, b.Bd, b.Bv, v.k_contact, v.c_contact, v.static_load,
                                np.ascontiguousarray(r, dtype=float), np.ascontiguousarray(rd, dtype=float), F,
                                self._settings, b)
        y = np.zeros_like(self.y)
        kern.vehicle_commit(b.yp, self._vs.P1, F, y)
        self.y, self.F = y, F
        self.step = pred.step
        self.last_iterations = int(it)
        return v.static_load + F

    @property
    def acceleration(self) -> np.ndarray:
        """Vehicle DOF accelerations (m/s², rad/s²) at the current step."""
        v, nd = self.vehicle, self.vehicle.n_dof
        if nd == 0:
            return np.zeros(0)
        return self._vs.Minv @ (v.L.T @ self.F - v.C @ self.y[nd:] - v.K @ self.y[:nd])
