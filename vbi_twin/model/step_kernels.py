"""The kernels of one coupled vehicle–bridge step, and the fused batch loop (``vbi_twin.model.jit``:
compiled by numba, or interpreted for a small run).

Within one step both subsystems are linear and each is integrated exactly (PIM) for contact forces
varying linearly across the step. The deck response under the wheels at step k+1 is then
``w = w_free − A_w Q`` and ``w' = w'_free − A_v Q`` (``Q`` the compressive contact loads, N; ``A_w``,
``A_v`` the contact flexibility over the step, exact from the propagator; ``w'`` includes the
convective term ``v ∂w/∂x``), and the vehicle's is ``L d = z_free + B_d F``. The contact law
``F = k (u − L d) + c (u' − L d')``, ``u = w + r``, closes the step (:func:`solve_contact`).

Every piece writes into caller-owned arrays and never allocates, so the fused loop
(:func:`run_steps`, whole crossings) and the step-wise steppers (``vbi_twin.model.steppers``, the ROS
nodes) run the same arithmetic. The arrays travel in the named tuples below; the kernels read them
by field name.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .jit import kernel

# contact solvers (SolverSettings.method)
NEWTON = 0        # Newton on the contact forces: exact Jacobian, one update, confirmed by the residual
FIXED_POINT = 1   # the classic partitioned fixed-point iteration with relaxation
METHOD_CODES = {"newton": NEWTON, "fixed_point": FIXED_POINT}


class StepCoefficients(NamedTuple):
    """What stays fixed over a crossing: the exact step matrices of both subsystems and the contacts."""

    T: np.ndarray      # (m, 2, 2) modal propagators
    g0: np.ndarray     # (m, 2) modal load integrals for p_k
    g1: np.ndarray     # (m, 2) ... for p_{k+1}
    dmx2: np.ndarray   # (m,) DMX², modal load per unit φᵀF (1/kg)
    Tv: np.ndarray     # (ns, ns) vehicle propagator, state y = [d, d']
    Pv0: np.ndarray    # (ns, nc) vehicle response to F_k
    Pv1: np.ndarray    # (ns, nc) ... to F_{k+1}
    L: np.ndarray      # (nc, nd) sprung point above each contact = L d
    k_contact: np.ndarray   # (nc,) N/m
    c_contact: np.ndarray   # (nc,) N·s/m
    static_load: np.ndarray  # (nc,) P0, N, downward on the deck


class SolverSettings(NamedTuple):
    """How the contact equations of a step are solved."""

    method: int        # NEWTON or FIXED_POINT
    tol: float         # converged when |ΔF| (or the Newton residual) <= tol · force scale
    max_iter: int
    relax: float       # relaxation of the fixed-point update


class StepInputs(NamedTuple):
    """Per-step contact data of a batch of B crossings over n steps (nc contacts, m modes)."""

    Phi: np.ndarray     # (B, n, nc, m) unity-scaled mode ordinates under the contacts (0 off the deck)
    Phix: np.ndarray    # (B, n, nc, m) their slopes ∂φ/∂x, 1/m
    speed: np.ndarray   # (B, n, nc) contact speeds, m/s
    r: np.ndarray       # (B, n, nc) road elevation under the contacts, m
    rd: np.ndarray      # (B, n, nc) its rate v·dr/dx, m/s
    n_active: np.ndarray  # (B,) int: member b runs only its first n_active[b] steps


class BatchState(NamedTuple):
    """The state carried from step to step, one row per crossing (updated in place)."""

    xi: np.ndarray      # (B, m) modal coordinates
    xi_dot: np.ndarray  # (B, m)
    y: np.ndarray       # (B, ns) vehicle state [d, d']
    F: np.ndarray       # (B, nc) dynamic contact forces, N, upward on the vehicle
    p: np.ndarray       # (B, m) modal acceleration load of the last step


class StepOutputs(NamedTuple):
    """Histories written by :func:`run_steps` (views into the caller's (B, nt, ...) arrays)."""

    xi: np.ndarray          # (B, n, m)
    xi_dot: np.ndarray      # (B, n, m)
    p: np.ndarray           # (B, n, m)
    y: np.ndarray           # (B, n, ns)
    Q: np.ndarray           # (B, n, nc) compressive contact loads, N
    deck_w: np.ndarray      # (B, n, nc) deck displacement under each contact, m
    iterations: np.ndarray  # (B, n) int, negative where not converged


class StepBuffers(NamedTuple):
    """Scratch arrays of one step (so the jitted pieces never allocate); see :func:`step_buffers`."""

    xp: np.ndarray      # (m,) free modal state at k+1
    vp: np.ndarray      # (m,)
    w: np.ndarray       # (nc,) free contact displacement
    wd: np.ndarray      # (nc,) its total time derivative
    Aw: np.ndarray      # (nc, nc) contact flexibility, m/N
    Av: np.ndarray      # (nc, nc) m/(N·s)
    yp: np.ndarray      # (ns,) free vehicle state at k+1
    z: np.ndarray       # (nc,) free sprung-point displacement L·d
    zd: np.ndarray      # (nc,)
    Bd: np.ndarray      # (nc, nc) sensitivity of L·d to F_{k+1}
    Bv: np.ndarray      # (nc, nc)
    A: np.ndarray       # (nc, nc) contact system matrix
    rhs: np.ndarray     # (nc,)
    R: np.ndarray       # (nc,) residual
    update: np.ndarray  # (nc,) change of F in an iteration
    work: np.ndarray    # (nc, nc + 1) elimination scratch
    Q: np.ndarray       # (nc,) compressive contact loads


def step_buffers(m: int, nc: int, ns: int) -> StepBuffers:
    """Zeroed scratch for m modes, nc contacts and a vehicle state of ns entries."""
    return StepBuffers(xp=np.zeros(m), vp=np.zeros(m), w=np.zeros(nc), wd=np.zeros(nc),
                       Aw=np.zeros((nc, nc)), Av=np.zeros((nc, nc)), yp=np.zeros(ns), z=np.zeros(nc),
                       zd=np.zeros(nc), Bd=np.zeros((nc, nc)), Bv=np.zeros((nc, nc)), A=np.zeros((nc, nc)),
                       rhs=np.zeros(nc), R=np.zeros(nc), update=np.zeros(nc), work=np.zeros((nc, nc + 1)),
                       Q=np.zeros(nc))


@kernel
def bridge_predict(T, g0, xi, xid, p, xp, vp):
    """Free modal state at k+1 (the known load p_k applied, p_{k+1} = 0) into xp, vp."""
    for r in range(xi.shape[0]):
        xp[r] = T[r, 0, 0] * xi[r] + T[r, 0, 1] * xid[r] + g0[r, 0] * p[r]
        vp[r] = T[r, 1, 0] * xi[r] + T[r, 1, 1] * xid[r] + g0[r, 1] * p[r]


@kernel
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


@kernel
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


@kernel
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


@kernel
def solve_contact(w_free, wd_free, Aw, Av, z_free, zd_free, Bd, Bv, kc, cc, P0, r, rd, F, settings, buf):
    """Dynamic contact forces F (N, upward on the vehicle) closing the step, in place (F holds the
    initial guess on entry). Returns the iterations, negative if not converged within max_iter."""
    nc = kc.shape[0]
    A, rhs, R, dF = buf.A, buf.rhs, buf.R, buf.update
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
    newton = settings.method == NEWTON
    for it in range(1, settings.max_iter + 1):
        for j in range(nc):
            s = rhs[j]
            for l in range(nc):
                s -= A[j, l] * F[l]
            R[j] = s
        if newton:
            _solve_small(A, R, dF, buf.work)
        else:
            for j in range(nc):
                dF[j] = settings.relax * R[j]
        err = 0.0
        for j in range(nc):
            F[j] += dF[j]
            err = max(err, abs(dF[j]))
        if newton:  # confirm with the residual of the updated forces
            err = 0.0
            for j in range(nc):
                s = rhs[j]
                for l in range(nc):
                    s -= A[j, l] * F[l]
                err = max(err, abs(s))
        if err <= settings.tol * scale:
            return it
    return -settings.max_iter


@kernel
def propagate_modal(T, g0, g1, p, xi0, xid0, xi, xid):
    """Exact PIM steps of uncoupled modes under modal loads p (n, m) linear within each step: fills
    xi, xid (n, m) from the state (xi0, xid0) at row 0 (rows 1.. are the later steps)."""
    n, m = p.shape
    for r in range(m):
        a, b = xi0[r], xid0[r]
        xi[0, r], xid[0, r] = a, b
        for k in range(1, n):
            a, b = (T[r, 0, 0] * a + T[r, 0, 1] * b + g0[r, 0] * p[k - 1, r] + g1[r, 0] * p[k, r],
                    T[r, 1, 0] * a + T[r, 1, 1] * b + g0[r, 1] * p[k - 1, r] + g1[r, 1] * p[k, r])
            xi[k, r], xid[k, r] = a, b


@kernel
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


@kernel
def vehicle_commit(yp, Pv1, F, y):
    """Vehicle state at k+1 under the step's dynamic contact forces F, into y."""
    for i in range(y.shape[0]):
        s = yp[i]
        for l in range(F.shape[0]):
            s += Pv1[i, l] * F[l]
        y[i] = s


@kernel
def run_steps(co, inputs, state, out, settings, buf):
    """Advance B independent crossings by up to ``inputs.Phi.shape[1]`` steps (member b stops after
    ``inputs.n_active[b]``): ``state`` is updated in place, every step is written to ``out``, and
    ``buf`` is the only scratch used.

    When there are no vehicle DOFs and no contact springs or dashpots (moving forces only, as in the MPS
    pre-run), the contact
    forces are the static loads: the contact system (identity, zero right-hand side) is not built or
    solved, and a step costs O(nc·m) instead of O(nc²·m + nc³); the numbers are the same bit for bit
    (the solver would return F = 0 after one iteration)."""
    B, n, nc, m = inputs.Phi.shape
    Q = buf.Q
    coupled = co.Tv.shape[0] > 0          # a vehicle with DOFs
    for j in range(nc):
        if co.k_contact[j] != 0.0 or co.c_contact[j] != 0.0:
            coupled = True
    for b in range(B):
        xi, xid, y, F, p = state.xi[b], state.xi_dot[b], state.y[b], state.F[b], state.p[b]
        for i in range(min(n, inputs.n_active[b])):
            Phi = inputs.Phi[b, i]
            bridge_predict(co.T, co.g0, xi, xid, p, buf.xp, buf.vp)
            if coupled:
                contact_response(Phi, inputs.Phix[b, i], inputs.speed[b, i], co.g1, co.dmx2, buf.xp, buf.vp,
                                 buf.w, buf.wd, buf.Aw, buf.Av)
                vehicle_predict(co.Tv, co.Pv0, co.Pv1, co.L, y, F, buf.yp, buf.z, buf.zd, buf.Bd, buf.Bv)
                it = solve_contact(buf.w, buf.wd, buf.Aw, buf.Av, buf.z, buf.zd, buf.Bd, buf.Bv, co.k_contact,
                                   co.c_contact, co.static_load, inputs.r[b, i], inputs.rd[b, i], F, settings, buf)
            else:
                for j in range(nc):
                    F[j] = 0.0
                it = 1
            for j in range(nc):
                Q[j] = co.static_load[j] + F[j]
            bridge_commit(buf.xp, buf.vp, co.g1, co.dmx2, Phi, Q, xi, xid, p)
            vehicle_commit(buf.yp, co.Pv1, F, y)
            out.xi[b, i] = xi
            out.xi_dot[b, i] = xid
            out.p[b, i] = p
            out.y[b, i] = y
            out.Q[b, i] = Q
            for j in range(nc):
                s = 0.0
                for rr in range(m):
                    s += Phi[j, rr] * xi[rr]
                out.deck_w[b, i, j] = s
            out.iterations[b, i] = it
