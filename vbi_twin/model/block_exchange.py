"""Block exchange: N coupled steps per bridge ⇄ vehicle round trip, exactly (no ROS here).

Over a block of steps k+1 … k+n the deck response under the contacts is affine in the block's
compressive contact loads Q_1 … Q_n (N):

    w_j  = w_free_j  − Σ_{i≤j} A_ji  Q_i          (m)
    w'_j = w'_free_j − Σ_{i≤j} A'_ji Q_i          (m/s, convective term v·∂w/∂x included)

- the **free response** is the deck advanced by PIM from its committed state at step k (the known load
  p_k applied over the first step) with no contact load in the block;
- the **flexibility** is block lower-triangular, exact from the PIM propagator: the diagonal blocks
  ``A_jj`` are the per-step contact flexibility of :meth:`BridgeStepper.predict`; below the diagonal it
  is factored in modal space, ``A_ji = Φ_j diag(lag_w[j−i]) Φ_iᵀ`` and
  ``A'_ji = (Φ_j diag(lag_v[j−i]) + Φv_j diag(lag_w[j−i])) Φ_iᵀ`` with ``Φ_j`` the mode shapes under
  the contacts at step j, ``Φv_j`` speed × slope, and the lag kernels ``lag[d] = DMX² · h_d``,
  ``h_1 = T g1 + g0``, ``h_d = T h_{d−1}`` (the effect on [ξ, ξ'] of a modal load d steps earlier),
  ``lag[0] = DMX² · g1``. Factored, a block costs O(n·nc·m) numbers on the wire instead of O(n²·nc²).

**Rule: forward substitution.** The vehicle solves the block's steps in order: for step j it subtracts
the known effect of the loads it has already found for steps i < j from the free response, then calls
the same per-step contact kernel as :func:`simulate` with the diagonal block ``A_jj``. Each step thus
sees exactly the deck it would see in the fused kernel, so

- with the linear contact the result equals the in-process computation to round-off (bit for bit for
  n = 1, and for the first step of every block);
- any per-step contact law, e.g. a wheel leaving the deck, is handled by the per-step kernel itself:
  the block needs no iteration over the exchange and no fallback to smaller blocks.

The bridge then commits the n loads step by step with the fused kernel's own commit, so its state is
the in-process recurrence under the loads it receives.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from vbi_twin.errors import FieldError

from . import jit
from . import step_kernels as kern
from .jit import kernel
from .steppers import BridgeStepper, VehicleStepper, modal_steps, solver_settings, vehicle_step_matrices

#: Wall time budgeted for one round trip (predict, solve, commit, two DDS hops) in the live latency, s:
#: the bridge releases a block at its instant (a timer armed for it), so this is processing time only.
EXCHANGE_ALLOWANCE_S = 0.005


def block_steps_for_latency(dt: float, max_latency: float, allowance: float = EXCHANGE_ALLOWANCE_S) -> int:
    """Largest block (steps) whose first step is published within ``max_latency`` (s) of its instant.

    Live, a block is released once its last step is due, so its first step waits (n − 1)·dt, then one
    round trip (``allowance``, s): n = ⌊(max_latency − allowance) / dt⌋ + 1, at least 1.
    """
    for name, value in (('dt', dt), ('max_latency', max_latency), ('allowance', allowance)):
        if not (math.isfinite(value) and value >= 0):
            raise FieldError(name, f'must be a finite time >= 0 s, got {value!r}')
    if dt <= 0:
        raise FieldError('dt', f'must be > 0 s, got {dt!r}')
    return max(1, int(math.floor((max_latency - allowance) / dt + 1e-9)) + 1)


def exchange_work(n_steps: int, block_steps: int, n_contacts: int, n_modes: int, n_states: int) -> float:
    """Multiply-adds (as :func:`jit.crossing_work`) of a crossing of ``n_steps`` exchanged in blocks of
    ``block_steps``: the coupled steps plus the forward substitution's sums over each block's earlier steps
    (2·j·m at step j of a block: about (block − 1)·m a step). Quadratic in the block: a 1501-step block
    (1e-5 s steps within 20 ms) of 10 modes is 15,000 a step, 25 times the coupled step of a half vehicle."""
    return (jit.crossing_work(n_steps, n_contacts, n_modes, n_states)
            + float(n_steps) * max(int(block_steps) - 1, 0) * int(n_modes))


class LiveBlockSizer:
    """Live block length that follows the machine's load: the largest n ≤ ``n_max`` with
    (n − 1)·dt + overhead ≤ ``max_latency``.

    The overhead is what a block's first step waits beyond the (n − 1)·dt of its block: the round trip and
    the pacing timer's wake-up, which grow when the machine is busy. It is taken as the largest measured
    over the last ``window`` blocks (:meth:`record`), and as ``allowance`` (s) before any is measured. A
    busy spell thus shortens the blocks from the next block on, and they grow back ``window`` blocks after
    it. The exchange is exact at every block length, so only the latency and the round trips change.
    """

    def __init__(self, dt: float, max_latency: float, n_max: int, allowance: float = EXCHANGE_ALLOWANCE_S,
                 window: int = 64) -> None:
        block_steps_for_latency(dt, max_latency, allowance)        # validates dt, max_latency, allowance
        if int(n_max) < 1:
            raise FieldError('block_steps', f'must be >= 1, got {n_max}')
        if int(window) < 1:
            raise FieldError('window', f'must be >= 1 block, got {window}')
        self.dt, self.max_latency, self.n_max = float(dt), float(max_latency), int(n_max)
        self.allowance = float(allowance)
        self._overheads: collections.deque[float] = collections.deque(maxlen=int(window))
        self.shortest = self.n_max          # the shortest block :meth:`steps` has given

    @property
    def overhead_s(self) -> float:
        """The overhead budgeted now, s: the largest of the window's, or the allowance before any."""
        return max(self._overheads) if self._overheads else self.allowance

    def steps(self) -> int:
        """Steps of the next block."""
        n = min(self.n_max, block_steps_for_latency(self.dt, self.max_latency, max(0.0, self.overhead_s)))
        self.shortest = min(self.shortest, n)
        return n

    def record(self, n_steps: int, latency_s: float) -> None:
        """A paced block of ``n_steps`` steps whose first step was committed ``latency_s`` (s) after its
        instant; non-finite latencies are ignored."""
        if math.isfinite(latency_s):
            self._overheads.append(float(latency_s) - (int(n_steps) - 1) * self.dt)


@dataclass(frozen=True)
class BlockPrediction:
    """What the bridge tells the vehicle for steps first_step … first_step + n − 1 (see module docstring)."""

    first_step: int
    w_free: np.ndarray     # (n, nc) m, free deck displacement under each contact
    wd_free: np.ndarray    # (n, nc) m/s, its total time derivative
    A_w: np.ndarray        # (n, nc, nc) m/N, diagonal blocks ∂w_j/∂Q_j
    A_v: np.ndarray        # (n, nc, nc) m/(N·s), ∂w'_j/∂Q_j
    phi: np.ndarray        # (n, nc, m) mode shapes under the contacts (unity-scaled)
    phi_v: np.ndarray      # (n, nc, m) 1/s, contact speed × mode slope
    lag_w: np.ndarray      # (n, m) m/N per unit shape², lag kernel on ξ for lags 0 … n − 1
    lag_v: np.ndarray      # (n, m) m/(N·s) per unit shape², lag kernel on ξ'

    @property
    def n_steps(self) -> int:
        return int(self.w_free.shape[0])

    @property
    def last_step(self) -> int:
        return self.first_step + self.n_steps - 1

    def flexibility(self) -> tuple[np.ndarray, np.ndarray]:
        """The dense block lower-triangular flexibility (n·nc, n·nc) for w and w' (for checks, m/N, m/(N·s))."""
        n, nc, _ = self.phi.shape
        Aw = np.zeros((n * nc, n * nc))
        Av = np.zeros((n * nc, n * nc))
        for j in range(n):
            Aw[j * nc:(j + 1) * nc, j * nc:(j + 1) * nc] = self.A_w[j]
            Av[j * nc:(j + 1) * nc, j * nc:(j + 1) * nc] = self.A_v[j]
            for i in range(j):
                d = j - i
                Aw[j * nc:(j + 1) * nc, i * nc:(i + 1) * nc] = (self.phi[j] * self.lag_w[d]) @ self.phi[i].T
                Av[j * nc:(j + 1) * nc, i * nc:(i + 1) * nc] = (self.phi[j] * self.lag_v[d]
                                                                 + self.phi_v[j] * self.lag_w[d]) @ self.phi[i].T
        return Aw, Av


@dataclass(frozen=True)
class BlockCommit:
    """The bridge's committed steps of a block: modal state per step and the deck under the contacts."""

    xi: np.ndarray         # (n, m) modal coordinates
    xi_dot: np.ndarray     # (n, m)
    p: np.ndarray          # (n, m) modal load (m/s² per unit coordinate)
    w: np.ndarray          # (n, nc) m, deck displacement under each contact
    wd: np.ndarray         # (n, nc) m/s, its total time derivative


@dataclass(frozen=True)
class BlockSolution:
    """The vehicle's solved steps of a block."""

    Q: np.ndarray          # (n, nc) N, compressive contact loads
    y: np.ndarray          # (n, 2·nd) vehicle state [d, d'] per step
    F: np.ndarray          # (n, nc) N, dynamic contact forces (upward on the vehicle)
    iterations: np.ndarray  # (n,) coupling iterations per step (< 0: not converged)


# ----------------------------------------------------------------------------- jitted block kernels
@kernel
def _block_free_response(T, g0, g1, dmx2, xi, xid, p, Phi, Phix, speed, w, wd, Aw, Av):
    """Free contact response and diagonal flexibility of every step of a block (no loads in the block)."""
    n, nc, m = Phi.shape
    sx, sv, sp = xi.copy(), xid.copy(), p.copy()
    xp, vp = np.zeros(m), np.zeros(m)
    for j in range(n):
        kern.bridge_predict(T, g0, sx, sv, sp, xp, vp)
        kern.contact_response(Phi[j], Phix[j], speed[j], g1, dmx2, xp, vp, w[j], wd[j], Aw[j], Av[j])
        for r in range(m):
            sx[r] = xp[r]
            sv[r] = vp[r]
            sp[r] = 0.0


@kernel
def _block_commit(T, g0, g1, dmx2, Phi, Phiv, Q, xi, xid, p, out_xi, out_xid, out_p, out_w, out_wd):
    """Commit the block's loads step by step (the fused kernel's predict + commit), in place."""
    n, nc, m = Phi.shape
    xp, vp = np.zeros(m), np.zeros(m)
    for j in range(n):
        kern.bridge_predict(T, g0, xi, xid, p, xp, vp)
        kern.bridge_commit(xp, vp, g1, dmx2, Phi[j], Q[j], xi, xid, p)
        for r in range(m):
            out_xi[j, r] = xi[r]
            out_xid[j, r] = xid[r]
            out_p[j, r] = p[r]
        for a in range(nc):
            sw = 0.0
            sv = 0.0
            for r in range(m):
                sw += Phi[j, a, r] * xi[r]
                sv += Phi[j, a, r] * xid[r] + Phiv[j, a, r] * xi[r]
            out_w[j, a] = sw
            out_wd[j, a] = sv


@kernel
def _block_solve(pred, co, r, rd, y, F, settings, buf, out_Q, out_y, out_F, out_it):
    """Forward substitution over the block: per step, the free response minus the effect of the loads
    already found for the block's earlier steps, then the per-step contact kernel with the diagonal
    block. y and F are advanced in place; ``pred`` holds the BlockPrediction arrays, ``co`` the vehicle's."""
    w_free, wd_free, Aw, Av, phi, phiv, lag_w, lag_v = pred
    Tv, Pv0, Pv1, L, kc, cc, P0 = co
    n, nc, m = phi.shape
    ns = y.shape[0]
    modal = np.zeros((n, m))              # Φ_iᵀ Q_i of the steps solved so far
    w, wd = buf.w, buf.wd
    for j in range(n):
        for a in range(nc):
            w[a] = w_free[j, a]
            wd[a] = wd_free[j, a]
        if j > 0:
            for q in range(m):
                ew = 0.0
                ev = 0.0
                for i in range(j):
                    ew += lag_w[j - i, q] * modal[i, q]
                    ev += lag_v[j - i, q] * modal[i, q]
                for a in range(nc):
                    w[a] -= phi[j, a, q] * ew
                    wd[a] -= phi[j, a, q] * ev + phiv[j, a, q] * ew
        kern.vehicle_predict(Tv, Pv0, Pv1, L, y, F, buf.yp, buf.z, buf.zd, buf.Bd, buf.Bv)
        it = kern.solve_contact(w, wd, Aw[j], Av[j], buf.z, buf.zd, buf.Bd, buf.Bv, kc, cc, P0, r[j], rd[j], F,
                                settings, buf)
        for a in range(nc):
            out_Q[j, a] = P0[a] + F[a]
        for q in range(m):
            s = 0.0
            for a in range(nc):
                s += phi[j, a, q] * out_Q[j, a]
            modal[j, q] = s
        kern.vehicle_commit(buf.yp, Pv1, F, y)
        for i in range(ns):
            out_y[j, i] = y[i]
        for a in range(nc):
            out_F[j, a] = F[a]
        out_it[j] = it


# ----------------------------------------------------------------------------- the two halves
def _points(x, y, speed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.ascontiguousarray(x, dtype=float)
    if x.ndim != 2:
        raise FieldError('x', f'contact positions must be (n_steps, n_contacts), got shape {x.shape}')
    y, speed = (np.ascontiguousarray(a if np.shape(a) == x.shape else np.broadcast_to(a, x.shape), dtype=float)
                for a in (y, speed))
    return x, y, speed


class BlockBridge:
    """The bridge half of the block exchange, advancing a :class:`BridgeStepper`'s public state."""

    def __init__(self, stepper: BridgeStepper, max_steps: int) -> None:
        if int(max_steps) < 1:
            raise FieldError('block_steps', f'must be >= 1, got {max_steps}')
        self.stepper = stepper
        b = stepper.bridge
        sm = modal_steps(b, stepper.dt)
        self._T, self._g0, self._g1 = sm.T, sm.g0, sm.g1
        self._dmx2 = np.ascontiguousarray(b.dmx**2)
        self.lag_w, self.lag_v = lag_kernels(self._T, self._g0, self._g1, self._dmx2, int(max_steps))

    @property
    def max_steps(self) -> int:
        return int(self.lag_w.shape[0])

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the block kernels now, not in the first live block."""
        m, nc = self.stepper.xi.size, 1
        z3, z2, z1 = np.zeros((1, nc, m)), np.zeros((1, nc)), np.zeros(m)
        _block_free_response(self._T, self._g0, self._g1, self._dmx2, z1, z1.copy(), z1.copy(), z3, z3.copy(), z2,
                             z2.copy(), z2.copy(), np.zeros((1, nc, nc)), np.zeros((1, nc, nc)))
        _block_commit(self._T, self._g0, self._g1, self._dmx2, z3, z3.copy(), z2, z1.copy(), z1.copy(), z1.copy(),
                      np.zeros((1, m)), np.zeros((1, m)), np.zeros((1, m)), z2.copy(), z2.copy())

    def predict(self, x, y, speed) -> BlockPrediction:
        """Free response and flexibility of the next n steps for contacts at x, y (n, nc) m, moving at speed (m/s)."""
        x, y, speed = _points(x, y, speed)
        n, nc = x.shape
        if not 1 <= n <= self.max_steps:
            raise FieldError('block_steps', f'a block has 1 to {self.max_steps} steps, got {n}')
        st = self.stepper
        m = st.xi.size
        shapes = st.bridge.shapes
        Phi = np.ascontiguousarray(shapes.values(x.ravel(), y.ravel())).reshape(n, nc, m)
        Phix = np.ascontiguousarray(shapes.slopes(x.ravel(), y.ravel())).reshape(n, nc, m)
        w, wd = np.zeros((n, nc)), np.zeros((n, nc))
        Aw, Av = np.zeros((n, nc, nc)), np.zeros((n, nc, nc))
        _block_free_response(self._T, self._g0, self._g1, self._dmx2, st.xi, st.xi_dot, st.p, Phi, Phix, speed,
                             w, wd, Aw, Av)
        return BlockPrediction(st.step + 1, w, wd, Aw, Av, Phi, speed[:, :, None] * Phix,
                               self.lag_w[:n].copy(), self.lag_v[:n].copy())

    def commit(self, prediction: BlockPrediction, Q) -> BlockCommit:
        """Apply the block's compressive loads Q (n, nc) N and advance the stepper to the block's last step."""
        st = self.stepper
        if prediction.first_step != st.step + 1:
            raise FieldError('first_step', f'block starts at step {prediction.first_step}, the bridge is at {st.step}')
        Q = np.ascontiguousarray(Q, dtype=float)
        n, nc, m = prediction.phi.shape
        if Q.shape != (n, nc):
            raise FieldError('Q', f'expected ({n}, {nc}) contact loads, got {Q.shape}')
        xi, xid, p = st.xi.copy(), st.xi_dot.copy(), st.p.copy()
        out = BlockCommit(np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, nc)), np.zeros((n, nc)))
        _block_commit(self._T, self._g0, self._g1, self._dmx2, prediction.phi, prediction.phi_v, Q, xi, xid, p,
                      out.xi, out.xi_dot, out.p, out.w, out.wd)
        st.xi, st.xi_dot, st.p = xi, xid, p
        st.step = prediction.last_step
        return out


def lag_kernels(T: np.ndarray, g0: np.ndarray, g1: np.ndarray, dmx2: np.ndarray, n: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Lag kernels (n, m) on ξ and ξ' of a modal load d = 0 … n − 1 steps earlier, scaled by DMX²."""
    h = np.zeros((n,) + g1.shape)
    h[0] = g1
    if n > 1:
        h[1] = np.einsum('rab,rb->ra', T, g1) + g0
    for d in range(2, n):
        h[d] = np.einsum('rab,rb->ra', T, h[d - 1])
    lag = h * dmx2[None, :, None]
    return np.ascontiguousarray(lag[:, :, 0]), np.ascontiguousarray(lag[:, :, 1])


class BlockVehicle:
    """The vehicle half: solves a block by forward substitution, advancing a :class:`VehicleStepper`'s state."""

    def __init__(self, stepper: VehicleStepper, dt: float, method: str = 'newton', tol: float = 1e-10,
                 max_iter: int = 20, relax: float = 0.5) -> None:
        self._settings = solver_settings(method, tol, max_iter, relax)
        self.stepper = stepper
        v = stepper.vehicle
        self._vs = vehicle_step_matrices(v, dt)
        self._co = (self._vs.T, self._vs.P0, self._vs.P1, np.ascontiguousarray(v.L), np.ascontiguousarray(v.k_contact),
                    np.ascontiguousarray(v.c_contact), np.ascontiguousarray(v.static_load))
        self._buf = kern.step_buffers(0, v.n_contacts, 2 * v.n_dof)

    def solve(self, prediction: BlockPrediction, r, rd) -> BlockSolution:
        """Contact loads of every step of the block and the vehicle advanced to its last step.

        ``r``, ``rd``: road elevation (m) and its rate (m/s) under each contact, (n, nc).
        """
        st = self.stepper
        n, nc, _ = prediction.phi.shape
        r = np.ascontiguousarray(r, dtype=float)
        rd = np.ascontiguousarray(rd, dtype=float)
        if r.shape != (n, nc) or rd.shape != (n, nc):
            raise FieldError('road', f'expected ({n}, {nc}) road inputs, got {r.shape} and {rd.shape}')
        y, F = st.y.copy(), st.F.copy()
        out = BlockSolution(np.zeros((n, nc)), np.zeros((n, y.size)), np.zeros((n, nc)), np.zeros(n, dtype=np.int64))
        arrays = tuple(np.ascontiguousarray(a, dtype=float) for a in (
            prediction.w_free, prediction.wd_free, prediction.A_w, prediction.A_v, prediction.phi, prediction.phi_v,
            prediction.lag_w, prediction.lag_v))
        _block_solve(arrays, self._co, r, rd, y, F, self._settings, self._buf, out.Q, out.y, out.F, out.iterations)
        st.y, st.F = y, F
        st.step = prediction.last_step
        st.last_iterations = int(out.iterations[-1])
        return out

    def warm_up(self, n_modes: int) -> None:
        """Compile (or load from numba's cache) the block solve now, on a copy of the state."""
        st = self.stepper
        nc = st.vehicle.n_contacts
        pred = BlockPrediction(st.step + 1, np.zeros((1, nc)), np.zeros((1, nc)), np.zeros((1, nc, nc)),
                               np.zeros((1, nc, nc)), np.zeros((1, nc, n_modes)), np.zeros((1, nc, n_modes)),
                               np.zeros((1, n_modes)), np.zeros((1, n_modes)))
        saved = (st.y.copy(), st.F.copy(), st.step, st.last_iterations)
        self.solve(pred, np.zeros((1, nc)), np.zeros((1, nc)))
        st.y, st.F, st.step, st.last_iterations = saved

    def accelerations(self, solution: BlockSolution) -> np.ndarray:
        """Vehicle DOF accelerations (n, nd) in m/s² (rad/s²) at every step of a solved block."""
        v = self.stepper.vehicle
        nd = v.n_dof
        if nd == 0:
            return np.zeros((solution.F.shape[0], 0))
        d, vel = solution.y[:, :nd], solution.y[:, nd:]
        return (solution.F @ v.L - vel @ v.C.T - d @ v.K.T) @ self._vs.Minv.T



def advance_free(stepper: BridgeStepper, n_steps: int) -> None:
    """Advance a bridge stepper by ``n_steps`` steps of free vibration (no contact load), in place.

    The first step applies the stepper's last modal load over the step (as ``free_step``); the rest
    is ``T^(n−1)`` per mode, by repeated squaring, so a long wait between vehicles costs O(log n).
    """
    n = int(n_steps)
    if n < 0:
        raise FieldError('n_steps', f'must be >= 0, got {n_steps}')
    if n == 0:
        return
    stepper.free_step()
    rest = n - 1
    if rest == 0:
        return
    sm = modal_steps(stepper.bridge, stepper.dt)
    power = np.broadcast_to(np.eye(2), sm.T.shape).copy()
    base = sm.T.copy()
    while rest:
        if rest & 1:
            power = power @ base
        base = base @ base
        rest >>= 1
    state = np.einsum('rab,rb->ra', power, np.column_stack([stepper.xi, stepper.xi_dot]))
    stepper.xi, stepper.xi_dot = state[:, 0].copy(), state[:, 1].copy()
    stepper.step += n - 1
