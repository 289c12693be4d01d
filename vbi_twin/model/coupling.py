"""Vehicle–bridge coupling: the PIM step kernel and the crossing simulation.

Within one step both subsystems are linear and each is integrated exactly (PIM) for contact
forces varying linearly across the step. The deck response under the wheels at step k+1 is then
``w = w_free − A_w Q`` and ``w' = w'_free − A_v Q`` (``Q`` the compressive contact loads, ``A_w``,
``A_v`` the contact flexibility over the step, exact from the propagator; ``w'`` includes the
convective term ``v ∂w/∂x``), and the vehicle's is ``L d = Lz_free + B_d F``. The contact law
``F = k (u − L d) + c (u' − L d')``, ``u = w + r``, closes the step. It is solved by Newton
iteration on the contact forces (``method="newton"``: exact Jacobian, so one update converges and
the residual check confirms it) or by the classic partitioned fixed-point iteration with
relaxation (``method="fixed_point"``), until ``|ΔF| ≤ tol·scale`` or ``max_iter``.

The same jitted pieces serve :func:`simulate` (whole crossings, batched over scenarios) and the
step-wise :class:`BridgeStepper` / :class:`VehicleStepper` used by the ROS nodes.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .kinematics import VehiclePath
from .pim import StepMatrices, linear_load_step, modal_step_matrices
from .roughness import RoadProfile, smooth_profile
from .vehicles import VehicleModel, combine

METHODS = {"newton": 0, "fixed_point": 1}
CHUNK_POINTS = 400_000  # contact-steps per batch member and chunk of mode-shape evaluation


# ----------------------------------------------------------------------------- jitted pieces
# Each piece writes into caller-owned buffers (no allocation per step); the fused kernel and the
# step-wise API below call the same pieces.
@njit(cache=True)
def bridge_predict(T, g0, xi, xid, p, xp, vp):
    """Free modal state at k+1 (the known load p_k applied, p_{k+1} = 0) into xp, vp."""
    for r in range(xi.shape[0]):
        xp[r] = T[r, 0, 0] * xi[r] + T[r, 0, 1] * xid[r] + g0[r, 0] * p[r]
        vp[r] = T[r, 1, 0] * xi[r] + T[r, 1, 1] * xid[r] + g0[r, 1] * p[r]


@njit(cache=True)
def contact_response(Phi, Phix, speed, g1, dmx2, xp, vp, w_free, wd_free, Aw, Av):
    """Free contact displacement/velocity and contact flexibility (A_w, A_v) at step k+1."""
    nc, m = Phi.shape
    for j in range(nc):
        sw = 0.0
        sv = 0.0
        for r in range(m):
            sw += Phi[j, r] * xp[r]
            sv += Phi[j, r] * vp[r] + speed[j] * Phix[j, r] * xp[r]
        w_free[j] = sw
        wd_free[j] = sv
    for j in range(nc):
        for l in range(nc):
            sw = 0.0
            sv = 0.0
            for r in range(m):
                q = dmx2[r] * Phi[l, r]
                sw += Phi[j, r] * g1[r, 0] * q
                sv += (Phi[j, r] * g1[r, 1] + speed[j] * Phix[j, r] * g1[r, 0]) * q
            Aw[j, l] = sw
            Av[j, l] = sv


@njit(cache=True)
def vehicle_predict(Tv, Pv0, Pv1, L, y, F, yp, z_free, zd_free, Bd, Bv):
    """Free vehicle state at k+1 and the sensitivity of L·d, L·d' to the new contact forces."""
    ns = y.shape[0]
    nd = ns // 2
    nc = L.shape[0]
    for i in range(ns):
        s = 0.0
        for l in range(ns):
            s += Tv[i, l] * y[l]
        for l in range(nc):
            s += Pv0[i, l] * F[l]
        yp[i] = s
    for j in range(nc):
        z = 0.0
        zd = 0.0
        for i in range(nd):
            z += L[j, i] * yp[i]
            zd += L[j, i] * yp[nd + i]
        z_free[j] = z
        zd_free[j] = zd
        for l in range(nc):
            bd = 0.0
            bv = 0.0
            for i in range(nd):
                bd += L[j, i] * Pv1[i, l]
                bv += L[j, i] * Pv1[nd + i, l]
            Bd[j, l] = bd
            Bv[j, l] = bv


@njit(cache=True)
def _solve_small(A, b, x, work):
    """x = A⁻¹ b by Gaussian elimination with partial pivoting (work: (n, n+1) scratch)."""
    n = b.shape[0]
    for i in range(n):
        for j in range(n):
            work[i, j] = A[i, j]
        work[i, n] = b[i]
    for c in range(n):
        piv = c
        for i in range(c + 1, n):
            if abs(work[i, c]) > abs(work[piv, c]):
                piv = i
        if piv != c:
            for j in range(n + 1):
                tmp = work[c, j]
                work[c, j] = work[piv, j]
                work[piv, j] = tmp
        for i in range(c + 1, n):
            f = work[i, c] / work[c, c]
            for j in range(c, n + 1):
                work[i, j] -= f * work[c, j]
    for i in range(n - 1, -1, -1):
        s = work[i, n]
        for j in range(i + 1, n):
            s -= work[i, j] * x[j]
        x[i] = s / work[i, i]


@njit(cache=True)
def solve_contact(w_free, wd_free, Aw, Av, z_free, zd_free, Bd, Bv, kc, cc, P0, r, rd, F,
                  method, tol, max_iter, relax, A, rhs, R, dF, work):
    """Dynamic contact forces F (N, upward on the vehicle) closing the step, in place (F holds the
    initial guess on entry). Returns the iterations, negative if not converged within max_iter."""
    nc = kc.shape[0]
    scale = 1e-300
    for j in range(nc):
        uw = w_free[j] + r[j] - z_free[j]
        uv = wd_free[j] + rd[j] - zd_free[j]
        for l in range(nc):
            uw -= Aw[j, l] * P0[l]
            uv -= Av[j, l] * P0[l]
            A[j, l] = kc[j] * (Aw[j, l] + Bd[j, l]) + cc[j] * (Av[j, l] + Bv[j, l])
        A[j, j] += 1.0
        rhs[j] = kc[j] * uw + cc[j] * uv
        scale = max(scale, abs(P0[j]), abs(rhs[j]))
    for it in range(1, max_iter + 1):
        for j in range(nc):
            s = rhs[j]
            for l in range(nc):
                s -= A[j, l] * F[l]
            R[j] = s
        if method == 0:
            _solve_small(A, R, dF, work)
        else:
            for j in range(nc):
                dF[j] = relax * R[j]
        err = 0.0
        for j in range(nc):
            F[j] += dF[j]
            err = max(err, abs(dF[j]))
        if method == 0:  # Newton: confirm with the residual of the updated forces
            err = 0.0
            for j in range(nc):
                s = rhs[j]
                for l in range(nc):
                    s -= A[j, l] * F[l]
                err = max(err, abs(s))
        if err <= tol * scale:
            return it
    return -max_iter


@njit(cache=True)
def bridge_commit(xp, vp, g1, dmx2, Phi, Q, xi, xid, p):
    """Modal state at k+1 under the compressive contact loads Q, into xi, xid, p."""
    nc, m = Phi.shape
    for r in range(m):
        s = 0.0
        for j in range(nc):
            s -= Phi[j, r] * Q[j]
        p[r] = dmx2[r] * s
        xi[r] = xp[r] + g1[r, 0] * p[r]
        xid[r] = vp[r] + g1[r, 1] * p[r]


@njit(cache=True)
def _vehicle_commit(yp, Pv1, F, y):
    for i in range(y.shape[0]):
        s = yp[i]
        for l in range(F.shape[0]):
            s += Pv1[i, l] * F[l]
        y[i] = s


class StepBuffers:
    """Scratch arrays for one scenario's step (so the jitted pieces never allocate)."""

    def __init__(self, m: int, nc: int, ns: int) -> None:
        self.xp, self.vp = np.zeros(m), np.zeros(m)
        self.w, self.wd = np.zeros(nc), np.zeros(nc)
        self.Aw, self.Av = np.zeros((nc, nc)), np.zeros((nc, nc))
        self.yp = np.zeros(ns)
        self.z, self.zd = np.zeros(nc), np.zeros(nc)
        self.Bd, self.Bv = np.zeros((nc, nc)), np.zeros((nc, nc))
        self.A, self.rhs, self.R, self.dF = np.zeros((nc, nc)), np.zeros(nc), np.zeros(nc), np.zeros(nc)
        self.work = np.zeros((nc, nc + 1))


@njit(cache=True)
def _run_steps(T, g0, g1, dmx2, Tv, Pv0, Pv1, L, kc, cc, P0, Phi, Phix, speed, r, rd, n_active,
               xi, xid, y, F, p, out_xi, out_xid, out_p, out_y, out_Q, out_w, out_iter,
               method, tol, max_iter, relax):
    """Advance B independent scenarios by up to Phi.shape[1] steps (member b stops after n_active[b]);
    state arrays are updated in place."""
    B, n, nc, m = Phi.shape
    ns = y.shape[1]
    xp, vp = np.zeros(m), np.zeros(m)
    w, wd, z, zd = np.zeros(nc), np.zeros(nc), np.zeros(nc), np.zeros(nc)
    Aw, Av, Bd, Bv, A = (np.zeros((nc, nc)), np.zeros((nc, nc)), np.zeros((nc, nc)), np.zeros((nc, nc)),
                         np.zeros((nc, nc)))
    rhs, R, dF, Q = np.zeros(nc), np.zeros(nc), np.zeros(nc), np.zeros(nc)
    work = np.zeros((nc, nc + 1))
    yp = np.zeros(ns)
    for b in range(B):
        for i in range(min(n, n_active[b])):
            bridge_predict(T, g0, xi[b], xid[b], p[b], xp, vp)
            contact_response(Phi[b, i], Phix[b, i], speed[b, i], g1, dmx2, xp, vp, w, wd, Aw, Av)
            vehicle_predict(Tv, Pv0, Pv1, L, y[b], F[b], yp, z, zd, Bd, Bv)
            it = solve_contact(w, wd, Aw, Av, z, zd, Bd, Bv, kc, cc, P0, r[b, i], rd[b, i], F[b],
                               method, tol, max_iter, relax, A, rhs, R, dF, work)
            for j in range(nc):
                Q[j] = P0[j] + F[b, j]
            bridge_commit(xp, vp, g1, dmx2, Phi[b, i], Q, xi[b], xid[b], p[b])
            _vehicle_commit(yp, Pv1, F[b], y[b])
            out_xi[b, i] = xi[b]
            out_xid[b, i] = xid[b]
            out_p[b, i] = p[b]
            out_y[b, i] = y[b]
            out_Q[b, i] = Q
            for j in range(nc):
                s = 0.0
                for rr in range(m):
                    s += Phi[b, i, j, rr] * xi[b, rr]
                out_w[b, i, j] = s
            out_iter[b, i] = it


# ----------------------------------------------------------------------------- model objects
@dataclass(frozen=True)
class VehicleStepMatrices:
    """Exact vehicle step for contact forces linear in the step: y1 = T y0 + P0 F0 + P1 F1 (y = [d, d'])."""

    T: np.ndarray
    P0: np.ndarray
    P1: np.ndarray
    Minv: np.ndarray


def vehicle_initial_state(vehicle: VehicleModel, r0: np.ndarray, rd0: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle state [d, d'] and dynamic contact forces F at t = 0: quasi-static equilibrium on the road
    under the contacts (the springs at their static compression relative to the road, ERRATA), following
    it at the road's rate: (K + Lᵀ k L) d = Lᵀ k r, likewise d' with r'. The deck starts undeflected."""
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


@dataclass(frozen=True)
class Traffic:
    """Vehicles, their paths along the deck and the road they ride."""

    vehicles: tuple[VehicleModel, ...]
    paths: tuple[VehiclePath, ...]
    road: RoadProfile = field(default_factory=smooth_profile)

    def __post_init__(self) -> None:
        if len(self.vehicles) == 0 or len(self.vehicles) != len(self.paths):
            raise ValueError("traffic: need one path per vehicle and at least one vehicle")

    @property
    def combined(self) -> VehicleModel:
        return combine(self.vehicles)

    def contact_kinematics(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Contact positions x (nt, nc), lateral positions y (nc,) and speeds (nt, nc)."""
        xs, ys, vs = [], [], []
        for veh, path in zip(self.vehicles, self.paths, strict=True):
            xref = path.position(t)
            vref = path.velocity(t)
            xs.append(xref[:, None] + veh.contact_x[None, :])
            vs.append(np.repeat(vref[:, None], veh.n_contacts, axis=1))
            ys.append(path.y + veh.contact_y)
        return np.hstack(xs), np.concatenate(ys), np.hstack(vs)


@dataclass
class SimulationResult:
    """Time histories of one crossing (SI units; see docs/ARCHITECTURE.md for signs)."""

    t: np.ndarray              # (nt,) s, t = k·dt
    xi: np.ndarray             # (nt, m) modal coordinates
    xi_dot: np.ndarray
    xi_ddot: np.ndarray
    vehicle_d: np.ndarray      # (nt, nd) from static equilibrium, z up
    vehicle_v: np.ndarray
    vehicle_a: np.ndarray
    contact_x: np.ndarray      # (nt, nc) m
    contact_y: np.ndarray      # (nc,) m
    contact_speed: np.ndarray  # (nt, nc) m/s
    contact_force: np.ndarray  # (nt, nc) N, compressive (downward on the deck)
    contact_deck_w: np.ndarray  # (nt, nc) m, deck displacement under each contact
    on_deck: np.ndarray        # (nt, nc) bool
    iterations: np.ndarray     # (nt,) coupling iterations per step (< 0: not converged)
    bridge: object             # ModalBasis
    traffic: Traffic
    dt: float
    method: str = "newton"

    def _shapes(self, x, y) -> np.ndarray:
        x = np.atleast_1d(np.asarray(x, float))
        return self.bridge.shapes.values(x, np.broadcast_to(np.asarray(y, float), x.shape))

    def displacement(self, x, y=0.0) -> np.ndarray:
        """Deck vertical displacement (m, up) at points (x, y): (nt, n)."""
        return self.xi @ self._shapes(x, y).T

    def velocity(self, x, y=0.0) -> np.ndarray:
        return self.xi_dot @ self._shapes(x, y).T

    def acceleration(self, x, y=0.0) -> np.ndarray:
        """Deck vertical acceleration (m/s², up, gravity excluded) at points (x, y): (nt, n)."""
        return self.xi_ddot @ self._shapes(x, y).T

    @property
    def converged(self) -> bool:
        return bool(np.all(self.iterations >= 0))

    @property
    def lift_off_steps(self) -> int:
        """Steps where some contact would pull on the deck (Q < 0): the linear model's wheel lift-off."""
        return int(np.sum(np.any(self.contact_force[1:] < 0, axis=1)))

    def iteration_stats(self) -> dict[str, float]:
        it = np.abs(self.iterations[1:])
        return {"mean": float(it.mean()) if it.size else 0.0, "max": int(it.max()) if it.size else 0,
                "not_converged_steps": int(np.sum(self.iterations[1:] < 0))}


_STEP_CACHE: dict[tuple, StepMatrices] = {}


def _contiguous_modal_steps(bridge, dt: float) -> StepMatrices:
    """PIM step matrices of a basis, cached by (ω, ζ, Δt): sweeps and repeated crossings reuse them."""
    key = (bridge.omega.tobytes(), np.asarray(bridge.zeta, float).tobytes(), float(dt))
    sm = _STEP_CACHE.get(key)
    if sm is None:
        raw = modal_step_matrices(bridge.omega, bridge.zeta, dt)
        sm = StepMatrices(np.ascontiguousarray(raw.T), np.ascontiguousarray(raw.g0), np.ascontiguousarray(raw.g1),
                          dt)
        if len(_STEP_CACHE) > 256:
            _STEP_CACHE.clear()
        _STEP_CACHE[key] = sm
    return sm


def _batch_kinematics(traffics: list[Traffic], t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact x (B, nt, nc), y (B, nt, nc) and speeds (B, nt, nc) of every traffic at times t (vectorised
    over the batch; the same formulas as VehiclePath.position/velocity)."""
    vehicles = traffics[0].vehicles
    cx = np.concatenate([v.contact_x for v in vehicles])
    cy = np.concatenate([v.contact_y for v in vehicles])
    owner = np.repeat(np.arange(len(vehicles)), [v.n_contacts for v in vehicles])
    par = np.array([[(p.x0, p.speed, p.accel, p.y, p.t_start) for p in tr.paths] for tr in traffics])  # (B, nv, 5)
    x0, v0, acc, y0, ts = (par[:, owner, i][:, None, :] for i in range(5))                             # (B, 1, nc)
    tau = np.clip(t[None, :, None] - ts, 0.0, None)
    stop = np.where(acc < 0, v0 / np.where(acc < 0, -acc, 1.0), np.inf)
    tau = np.minimum(tau, stop)
    X = x0 + v0 * tau + 0.5 * acc * tau**2 + cx
    S = np.where(t[None, :, None] < ts, 0.0, v0 + acc * tau)
    Y = np.broadcast_to(y0 + cy, X.shape).copy()
    return X, Y, S


def _check_dt(dt: float) -> None:
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"simulation.dt: must be a positive time step in s, got {dt}")


def simulate_batch(bridge, traffics: list[Traffic], dt: float, durations: list[float] | np.ndarray,
                   method: str = "newton", tol: float = 1e-10, max_iter: int = 20, relax: float = 0.5,
                   progress: bool = False) -> list[SimulationResult]:
    """Simulate several crossings with the same bridge and vehicle models at once (batched kernel).

    The traffics may differ in paths (speed, acceleration, entry) and road profiles only.
    """
    _check_dt(dt)
    if method not in METHODS:
        raise ValueError(f"coupling.method: must be one of {sorted(METHODS)}, got {method!r}")
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"coupling.tol: must be > 0, got {tol}")
    if int(max_iter) < 1:
        raise ValueError(f"coupling.max_iter: must be >= 1, got {max_iter}")
    veh = traffics[0].combined
    for tr in traffics[1:]:
        if len(tr.vehicles) == len(traffics[0].vehicles) and all(
                a is b for a, b in zip(tr.vehicles, traffics[0].vehicles, strict=True)):
            continue  # the same model objects
        other = tr.combined
        if other.M.shape != veh.M.shape or other.n_contacts != veh.n_contacts or not (
                np.array_equal(other.M, veh.M) and np.array_equal(other.K, veh.K)
                and np.array_equal(other.C, veh.C) and np.array_equal(other.L, veh.L)
                and np.array_equal(other.static_load, veh.static_load)
                and np.array_equal(other.k_contact, veh.k_contact)
                and np.array_equal(other.c_contact, veh.c_contact)
                and np.array_equal(other.contact_x, veh.contact_x)
                and np.array_equal(other.contact_y, veh.contact_y)
                and [v.n_contacts for v in tr.vehicles] == [v.n_contacts for v in traffics[0].vehicles]):
            raise ValueError("simulate_batch: all traffics must share the same vehicle models")
    durations = np.broadcast_to(np.asarray(durations, float), (len(traffics),))
    if np.any(~np.isfinite(durations)) or np.any(durations <= 0):
        raise ValueError(f"simulation.duration: must be > 0 s, got {durations.tolist()}")
    nts = np.rint(durations / dt).astype(int) + 1
    nt = int(nts.max())
    t = np.arange(nt) * dt
    B, nc, m = len(traffics), veh.n_contacts, bridge.omega.size
    sm = _contiguous_modal_steps(bridge, dt)
    vs = vehicle_step_matrices(veh, dt)
    dmx2 = np.ascontiguousarray(bridge.dmx**2)
    L = np.ascontiguousarray(veh.L)
    kc, cc, P0 = veh.k_contact.copy(), veh.c_contact.copy(), veh.static_load.copy()
    ns = 2 * veh.n_dof

    X, Y, S = _batch_kinematics(traffics, t)
    R = np.zeros((B, nt, nc))
    RD = np.zeros((B, nt, nc))
    for b, tr in enumerate(traffics):
        if not tr.road.is_smooth:
            R[b] = tr.road.elevation(X[b], Y[b])
            RD[b] = tr.road.slope(X[b], Y[b]) * S[b]

    out_xi = np.zeros((B, nt, m))
    out_xid = np.zeros((B, nt, m))
    out_p = np.zeros((B, nt, m))
    out_y = np.zeros((B, nt, ns))
    out_Q = np.zeros((B, nt, nc))
    out_w = np.zeros((B, nt, nc))
    out_it = np.zeros((B, nt), dtype=np.int64)

    active = np.arange(nt)[None, :] < nts[:, None]          # (B, nt) steps each member really runs
    on_deck_all = bridge.shapes.on_deck(X.ravel()).reshape(X.shape)

    def shapes_at(lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """Mode shapes and slopes under the contacts for steps lo..hi-1, evaluated only where needed."""
        shp = (B, hi - lo, nc, m)
        need = (on_deck_all[:, lo:hi] & active[:, lo:hi, None]).ravel()
        Phi = np.zeros((need.size, m))
        Phix = np.zeros((need.size, m))
        if need.any():
            xx, yy = X[:, lo:hi].ravel()[need], Y[:, lo:hi].ravel()[need]
            Phi[need] = bridge.shapes.values(xx, yy)
            Phix[need] = bridge.shapes.slopes(xx, yy)
        return Phi.reshape(shp), Phix.reshape(shp)

    # step 0: deck at rest, vehicles in quasi-static equilibrium on the road under their contacts
    Phi0, _ = shapes_at(0, 1)
    y = np.zeros((B, ns))
    F = np.zeros((B, nc))
    for b in range(B):
        y[b], F[b] = vehicle_initial_state(veh, R[b, 0], RD[b, 0])
    Q0 = P0 + F
    p = np.ascontiguousarray(-np.einsum("bjr,bj->br", Phi0[:, 0], Q0) * dmx2)
    xi = np.zeros((B, m))
    xid = np.zeros((B, m))
    out_p[:, 0], out_Q[:, 0], out_y[:, 0] = p, Q0, y

    chunk = max(1, CHUNK_POINTS // max(1, B * nc))
    code = METHODS[method]
    for lo in range(1, nt, chunk):
        hi = min(nt, lo + chunk)
        Phi, Phix = shapes_at(lo, hi)
        sl = slice(lo, hi)
        _run_steps(sm.T, sm.g0, sm.g1, dmx2, vs.T, vs.P0, vs.P1, L, kc, cc, P0, Phi, Phix,
                   np.ascontiguousarray(S[:, sl]), np.ascontiguousarray(R[:, sl]),
                   np.ascontiguousarray(RD[:, sl]), np.maximum(nts - lo, 0), xi, xid, y, F, p,
                   out_xi[:, sl], out_xid[:, sl], out_p[:, sl], out_y[:, sl], out_Q[:, sl],
                   out_w[:, sl], out_it[:, sl], code, float(tol), int(max_iter), float(relax))
        if progress:
            print(f"\rstep {hi - 1}/{nt - 1}", end="", file=sys.stderr)
    if progress:
        print(file=sys.stderr)

    bad = ~np.isfinite(out_xi).all(axis=2) | ~np.isfinite(out_Q).all(axis=2)
    if bad.any():
        b, k = np.argwhere(bad)[0]
        raise FloatingPointError(f"simulation diverged (non-finite state) in scenario {b} at step {k}, "
                                 f"t = {k * dt:.6g} s: check dt, stiffness and damping inputs")
    results = []
    omega2 = bridge.omega**2
    two_zw = 2 * bridge.zeta * bridge.omega
    nd = veh.n_dof
    for b in range(B):
        n = nts[b]
        xi_b, xid_b = out_xi[b, :n], out_xid[b, :n]
        xidd = out_p[b, :n] - two_zw * xid_b - omega2 * xi_b
        d, v = out_y[b, :n, :nd], out_y[b, :n, nd:]
        if nd:
            Fdyn = out_Q[b, :n] - P0
            a = (Fdyn @ L - v @ veh.C.T - d @ veh.K.T) @ vs.Minv.T
        else:
            a = np.zeros((n, 0))
        results.append(SimulationResult(
            t=t[:n].copy(), xi=xi_b, xi_dot=xid_b, xi_ddot=xidd, vehicle_d=d, vehicle_v=v, vehicle_a=a,
            contact_x=X[b, :n], contact_y=Y[b, 0].copy(), contact_speed=S[b, :n], contact_force=out_Q[b, :n],
            contact_deck_w=out_w[b, :n], on_deck=on_deck_all[b, :n], iterations=out_it[b, :n],
            bridge=bridge, traffic=traffics[b], dt=float(dt), method=method))
    return results


def simulate(bridge, traffic: Traffic, dt: float, duration: float, method: str = "newton",
             tol: float = 1e-10, max_iter: int = 20, relax: float = 0.5,
             progress: bool = False) -> SimulationResult:
    """Simulate one crossing: modal bridge (PIM) ⇄ vehicles through the contact springs."""
    return simulate_batch(bridge, [traffic], dt, [duration], method, tol, max_iter, relax, progress)[0]


# ----------------------------------------------------------------------------- step-wise API (ROS nodes)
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

    def __init__(self, bridge, dt: float) -> None:
        _check_dt(dt)
        self.bridge = bridge
        self.dt = float(dt)
        self._sm = _contiguous_modal_steps(bridge, dt)
        self._dmx2 = np.ascontiguousarray(bridge.dmx**2)
        m = bridge.omega.size
        self.step = 0
        self.xi = np.zeros(m)
        self.xi_dot = np.zeros(m)
        self.p = np.zeros(m)
        self._pending: tuple | None = None

    def initialize(self, x: np.ndarray, y: np.ndarray, Q: np.ndarray) -> None:
        """Step 0: deck at rest, loaded by compressive contact loads Q (N) at (x, y)."""
        Phi = self.bridge.shapes.values(np.asarray(x, float), np.asarray(y, float))
        self.p = -self._dmx2 * (Phi.T @ np.asarray(Q, float))
        self.step = 0

    def predict(self, x: np.ndarray, y: np.ndarray, speed: np.ndarray) -> ContactPrediction:
        """Free response and contact flexibility at step k+1 for contacts at (x, y) moving at ``speed``."""
        x = np.ascontiguousarray(x, dtype=float)
        y = np.ascontiguousarray(np.broadcast_to(y, x.shape), dtype=float)
        nc, m = x.size, self.xi.size
        Phi = np.ascontiguousarray(self.bridge.shapes.values(x, y)).reshape(nc, m)
        Phix = np.ascontiguousarray(self.bridge.shapes.slopes(x, y)).reshape(nc, m)
        xp, vp = np.zeros(m), np.zeros(m)
        w, wd, Aw, Av = np.zeros(nc), np.zeros(nc), np.zeros((nc, nc)), np.zeros((nc, nc))
        bridge_predict(self._sm.T, self._sm.g0, self.xi, self.xi_dot, self.p, xp, vp)
        contact_response(Phi, Phix, np.ascontiguousarray(speed, dtype=float), self._sm.g1, self._dmx2, xp, vp,
                         w, wd, Aw, Av)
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
        bridge_commit(xp, vp, self._sm.g1, self._dmx2, Phi, Q, xi, xid, p)
        self.xi, self.xi_dot, self.p = xi, xid, p
        self._pending = None
        self.step += 1

    def free_step(self) -> None:
        """Advance one step with no contact load (free vibration, e.g. when the vehicles are lost)."""
        self.predict(np.zeros(0), np.zeros(0), np.zeros(0))
        self.commit(np.zeros(0))

    @property
    def xi_ddot(self) -> np.ndarray:
        b = self.bridge
        return self.p - 2 * b.zeta * b.omega * self.xi_dot - b.omega**2 * self.xi


class VehicleStepper:
    """The vehicle half: solves the coupled step from the bridge's prediction, in one round trip."""

    def __init__(self, vehicle: VehicleModel, dt: float, method: str = "newton", tol: float = 1e-10,
                 max_iter: int = 20, relax: float = 0.5) -> None:
        _check_dt(dt)
        if method not in METHODS:
            raise ValueError(f"coupling.method: must be one of {sorted(METHODS)}, got {method!r}")
        self.vehicle = vehicle
        self._vs = vehicle_step_matrices(vehicle, dt)
        self._method, self._tol, self._max_iter, self._relax = METHODS[method], float(tol), int(max_iter), relax
        self.y = np.zeros(2 * vehicle.n_dof)
        self.F = np.zeros(vehicle.n_contacts)
        self._L = np.ascontiguousarray(vehicle.L)
        self._buf = StepBuffers(0, vehicle.n_contacts, 2 * vehicle.n_dof)
        self.step = 0
        self.last_iterations = 0

    def initialize(self, r: np.ndarray, rd: np.ndarray) -> np.ndarray:
        """Step 0 in quasi-static equilibrium on the road (see vehicle_initial_state); returns Q0 (N)."""
        self.y, self.F = vehicle_initial_state(self.vehicle, r, rd)
        self.step = 0
        return self.vehicle.static_load + self.F

    def solve(self, pred: ContactPrediction, r: np.ndarray, rd: np.ndarray) -> np.ndarray:
        """Contact forces for step k+1 and the vehicle advanced to it; returns compressive Q (N)."""
        v, b = self.vehicle, self._buf
        vehicle_predict(self._vs.T, self._vs.P0, self._vs.P1, self._L, self.y, self.F, b.yp, b.z, b.zd, b.Bd, b.Bv)
        F = self.F.copy()
        it = solve_contact(np.ascontiguousarray(pred.w_free, dtype=float),
                           np.ascontiguousarray(pred.wd_free, dtype=float),
                           np.ascontiguousarray(pred.A_w, dtype=float), np.ascontiguousarray(pred.A_v, dtype=float),
                           b.z, b.zd, b.Bd, b.Bv, v.k_contact, v.c_contact, v.static_load,
                           np.ascontiguousarray(r, dtype=float), np.ascontiguousarray(rd, dtype=float), F,
                           self._method, self._tol, self._max_iter, self._relax, b.A, b.rhs, b.R, b.dF, b.work)
        y = np.zeros_like(self.y)
        _vehicle_commit(b.yp, self._vs.P1, F, y)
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
