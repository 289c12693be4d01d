"""Vehicle–bridge crossings: the batch driver over the fused step kernel.

:func:`simulate_batch` runs whole crossings (several at once when they share the bridge and the
vehicle models) in named steps: check the settings, build the step coefficients, lay out the
contact paths and the road under them, start from the quasi-static state, advance the fused kernel
(:func:`vbi_twin.model.step_kernels.run_steps`) chunk by chunk, and collect one
:class:`SimulationResult` per crossing. The physics of a step is in ``step_kernels``; the step-wise
API the ROS nodes use (:class:`BridgeStepper`, :class:`VehicleStepper`) is in ``steppers``; both run
the same jitted pieces. This module re-exports the names callers use.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING

import numpy as np

from ..errors import FieldError
from . import jit
from . import step_kernels as kern
from .results import SimulationResult
from .steppers import (
    BridgeStepper,
    ContactPrediction,
    VehicleStepMatrices,
    VehicleStepper,
    check_time_step,
    modal_steps,
    solver_settings,
    vehicle_initial_state,
    vehicle_step_matrices,
)
from .traffic import Traffic, batch_contact_kinematics
from .vehicles import VehicleModel

if TYPE_CHECKING:
    from .modes import ModalBasis

__all__ = ['BridgeStepper', 'ContactPrediction', 'SimulationResult', 'Traffic', 'VehicleStepper', 'simulate',
           'simulate_batch', 'simulate_from_state']

CHUNK_BYTES = 64 * 2**20  # mode ordinates and slopes under the contacts evaluated per chunk of steps

ShapesAt = Callable[[int, int], tuple[np.ndarray, np.ndarray]]


def _same_vehicle(a: VehicleModel, b: VehicleModel) -> bool:
    """Whether two (combined) vehicle models have the same matrices and contacts."""
    names = ('M', 'K', 'C', 'L', 'static_load', 'k_contact', 'c_contact', 'contact_x', 'contact_y')
    return a.M.shape == b.M.shape and a.n_contacts == b.n_contacts and all(
        np.array_equal(getattr(a, n), getattr(b, n)) for n in names)


def _shared_vehicle(traffics: Sequence[Traffic]) -> VehicleModel:
    """The combined vehicle model every traffic of the batch shares (ValueError if they differ)."""
    first = traffics[0]
    vehicle = first.combined
    counts = [v.n_contacts for v in first.vehicles]
    for tr in traffics[1:]:
        if len(tr.vehicles) == len(first.vehicles) and all(
                a is b for a, b in zip(tr.vehicles, first.vehicles, strict=True)):
            continue  # the same model objects
        if not (_same_vehicle(tr.combined, vehicle) and [v.n_contacts for v in tr.vehicles] == counts):
            raise ValueError("simulate_batch: all traffics must share the same vehicle models")
    return vehicle


def _step_counts(durations: Sequence[float] | np.ndarray, dt: float, n_members: int) -> np.ndarray:
    """Time samples of each crossing (steps + 1), from durations in s."""
    durations = np.broadcast_to(np.asarray(durations, float), (n_members,))
    if np.any(~np.isfinite(durations)) or np.any(durations <= 0):
        raise FieldError("simulation.duration", f"must be > 0 s, got {durations.tolist()}")
    return np.rint(durations / dt).astype(int) + 1


def _coefficients(bridge: ModalBasis, vehicle: VehicleModel, vs: VehicleStepMatrices, dt: float
                  ) -> kern.StepCoefficients:
    """Exact step matrices of the bridge modes over dt (s) and of the vehicle (vs), and the contact laws."""
    sm = modal_steps(bridge, dt)
    return kern.StepCoefficients(T=sm.T, g0=sm.g0, g1=sm.g1, dmx2=np.ascontiguousarray(bridge.dmx**2),
                                 Tv=vs.T, Pv0=vs.P0, Pv1=vs.P1, L=np.ascontiguousarray(vehicle.L),
                                 k_contact=vehicle.k_contact.copy(), c_contact=vehicle.c_contact.copy(),
                                 static_load=vehicle.static_load.copy())


def _road_under_contacts(traffics: Sequence[Traffic], X: np.ndarray, Y: np.ndarray, S: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Road elevation r (m) and its rate v·dr/dx (m/s) under every contact, (B, nt, nc) each."""
    R = np.zeros(X.shape)
    RD = np.zeros(X.shape)
    for b, tr in enumerate(traffics):
        if not tr.road.is_smooth:
            R[b] = tr.road.elevation(X[b], Y[b])
            RD[b] = tr.road.slope(X[b], Y[b]) * S[b]
    return R, RD


def _contact_shapes(bridge: ModalBasis, X: np.ndarray, Y: np.ndarray, needed: np.ndarray) -> ShapesAt:
    """``shapes_at(lo, hi)``: mode ordinates and slopes (B, hi − lo, nc, m) under the contacts for steps
    lo..hi−1, evaluated only where ``needed`` (on the deck, in a member's active steps), else 0."""
    m = bridge.omega.size

    def shapes_at(lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        shape = X[:, lo:hi].shape + (m,)
        need = needed[:, lo:hi].ravel()
        Phi = np.zeros((need.size, m))
        Phix = np.zeros((need.size, m))
        if need.any():
            xx, yy = X[:, lo:hi].ravel()[need], Y[:, lo:hi].ravel()[need]
            Phi[need] = bridge.shapes.values(xx, yy)
            Phix[need] = bridge.shapes.slopes(xx, yy)
        return Phi.reshape(shape), Phix.reshape(shape)

    return shapes_at


def _allocate_outputs(n_members: int, nt: int, m: int, ns: int, nc: int) -> kern.StepOutputs:
    """Zeroed histories of every member."""
    return kern.StepOutputs(xi=np.zeros((n_members, nt, m)), xi_dot=np.zeros((n_members, nt, m)),
                            p=np.zeros((n_members, nt, m)), y=np.zeros((n_members, nt, ns)),
                            Q=np.zeros((n_members, nt, nc)), deck_w=np.zeros((n_members, nt, nc)),
                            iterations=np.zeros((n_members, nt), dtype=np.int64))


def _initial_state(vehicle: VehicleModel, co: kern.StepCoefficients, Phi0: np.ndarray, R: np.ndarray,
                   RD: np.ndarray, out: kern.StepOutputs) -> kern.BatchState:
    """Step 0: deck at rest, vehicles in quasi-static equilibrium on the road under their contacts
    (Phi0: (B, nc, m) mode ordinates under the contacts at t = 0); written to ``out`` at index 0."""
    n_members, nc, m = Phi0.shape
    y = np.zeros((n_members, 2 * vehicle.n_dof))
    F = np.zeros((n_members, nc))
    for b in range(n_members):
        y[b], F[b] = vehicle_initial_state(vehicle, R[b, 0], RD[b, 0])
    Q0 = co.static_load + F
    p = np.ascontiguousarray(-np.einsum("bjr,bj->br", Phi0, Q0) * co.dmx2)
    out.p[:, 0], out.Q[:, 0], out.y[:, 0] = p, Q0, y
    return kern.BatchState(xi=np.zeros((n_members, m)), xi_dot=np.zeros((n_members, m)), y=y, F=F, p=p)


def _advance(co: kern.StepCoefficients, shapes_at: ShapesAt, S: np.ndarray, R: np.ndarray, RD: np.ndarray,
             n_samples: np.ndarray, state: kern.BatchState, out: kern.StepOutputs, settings: kern.SolverSettings,
             progress: bool) -> None:
    """Steps 1 … nt−1 of every member through the fused kernel, in chunks of mode-shape evaluation."""
    n_members, nt, nc = S.shape
    buf = kern.step_buffers(co.dmx2.size, nc, co.Tv.shape[0])
    chunk = max(1, CHUNK_BYTES // max(1, n_members * nc * co.dmx2.size * 8 * 4))   # Phi, Phix and scratch
    for lo in range(1, nt, chunk):
        hi = min(nt, lo + chunk)
        Phi, Phix = shapes_at(lo, hi)
        sl = slice(lo, hi)
        inputs = kern.StepInputs(Phi=Phi, Phix=Phix, speed=np.ascontiguousarray(S[:, sl]),
                                 r=np.ascontiguousarray(R[:, sl]), rd=np.ascontiguousarray(RD[:, sl]),
                                 n_active=np.maximum(n_samples - lo, 0))
        kern.run_steps(co, inputs, state, kern.StepOutputs(*(a[:, sl] for a in out)), settings, buf)
        if progress:
            print(f"\rstep {hi - 1}/{nt - 1}", end="", file=sys.stderr)
    if progress:
        print(file=sys.stderr)


def _check_finite(out: kern.StepOutputs, dt: float) -> None:
    """FloatingPointError naming the first member and step whose state is not finite."""
    bad = ~np.isfinite(out.xi).all(axis=2) | ~np.isfinite(out.Q).all(axis=2)
    if bad.any():
        b, k = np.argwhere(bad)[0]
        raise FloatingPointError(f"simulation diverged (non-finite state) in scenario {b} at step {k}, "
                                 f"t = {k * dt:.6g} s: check dt, stiffness and damping inputs")


def simulate_batch(bridge: ModalBasis, traffics: list[Traffic], dt: float, durations: Sequence[float] | np.ndarray,
                   method: str = "newton", tol: float = 1e-10, max_iter: int = 20, relax: float = 0.5,
                   progress: bool = False) -> list[SimulationResult]:
    """Simulate several crossings of ``bridge`` at once (batched kernel), time step dt (s), each for its
    duration (s); ``method``, ``tol``, ``max_iter``, ``relax``: the contact solver (docs/engine.md).

    The traffics may differ in paths (speed, acceleration, entry) and road profiles only.
    """
    check_time_step(dt)
    settings = solver_settings(method, tol, max_iter, relax)
    vehicle = _shared_vehicle(traffics)
    n_samples = _step_counts(durations, dt, len(traffics))
    t = np.arange(int(n_samples.max())) * dt
    vs = vehicle_step_matrices(vehicle, dt)
    co = _coefficients(bridge, vehicle, vs, dt)
    X, y, S = batch_contact_kinematics(traffics, t)
    Y = np.broadcast_to(y[:, None, :], X.shape)
    R, RD = _road_under_contacts(traffics, X, Y, S)
    on_deck = bridge.shapes.on_deck(X.ravel()).reshape(X.shape)
    active = np.arange(t.size)[None, :] < n_samples[:, None]          # (B, nt) steps each member really runs
    shapes_at = _contact_shapes(bridge, X, Y, on_deck & active[:, :, None])
    out = _allocate_outputs(len(traffics), t.size, bridge.omega.size, 2 * vehicle.n_dof, vehicle.n_contacts)
    jit.plan(jit.crossing_work(int(n_samples.max()) - 1, vehicle.n_contacts, bridge.omega.size, 2 * vehicle.n_dof,
                               len(traffics)))
    state = _initial_state(vehicle, co, shapes_at(0, 1)[0][:, 0], R, RD, out)
    _advance(co, shapes_at, S, R, RD, n_samples, state, out, settings, progress)
    _check_finite(out, dt)
    return [_member_result(b, int(n_samples[b]), t, bridge, vehicle, vs.Minv, traffics[b], X, y, S, on_deck, out,
                           dt, method) for b in range(len(traffics))]


def _member_result(b: int, n: int, t: np.ndarray, bridge: ModalBasis, vehicle: VehicleModel, Minv: np.ndarray,
                   traffic: Traffic, X: np.ndarray, y: np.ndarray, S: np.ndarray, on_deck: np.ndarray,
                   out: kern.StepOutputs, dt: float, method: str) -> SimulationResult:
    """The first n samples of member b as a SimulationResult, with the modal and vehicle accelerations."""
    xi, xi_dot = out.xi[b, :n], out.xi_dot[b, :n]
    xi_ddot = out.p[b, :n] - 2 * bridge.zeta * bridge.omega * xi_dot - bridge.omega**2 * xi
    nd = vehicle.n_dof
    d, v = out.y[b, :n, :nd], out.y[b, :n, nd:]
    if nd:
        F = out.Q[b, :n] - vehicle.static_load
        a = (F @ vehicle.L - v @ vehicle.C.T - d @ vehicle.K.T) @ Minv.T
    else:
        a = np.zeros((n, 0))
    return SimulationResult(
        t=t[:n].copy(), xi=xi, xi_dot=xi_dot, xi_ddot=xi_ddot, vehicle_d=d, vehicle_v=v, vehicle_a=a,
        contact_x=X[b, :n], contact_y=y[b].copy(), contact_speed=S[b, :n], contact_force=out.Q[b, :n],
        contact_deck_w=out.deck_w[b, :n], on_deck=on_deck[b, :n], iterations=out.iterations[b, :n],
        bridge=bridge, traffic=traffic, dt=float(dt), method=method)


def simulate(bridge: ModalBasis, traffic: Traffic, dt: float, duration: float, method: str = "newton",
             tol: float = 1e-10, max_iter: int = 20, relax: float = 0.5,
             progress: bool = False) -> SimulationResult:
    """Simulate one crossing: modal bridge (PIM) ⇄ vehicles through the contact springs (dt, duration in s)."""
    return simulate_batch(bridge, [traffic], dt, [duration], method, tol, max_iter, relax, progress)[0]


def simulate_from_state(bridge: ModalBasis, traffic: Traffic, dt: float, k0: int, k1: int, xi0: np.ndarray,
                        xid0: np.ndarray, method: str = "newton", tol: float = 1e-10, max_iter: int = 20,
                        relax: float = 0.5, block: int = 4096) -> Iterator[tuple[int, np.ndarray, np.ndarray,
                                                                                 np.ndarray]]:
    """Steps k0 … k1 (t = k·dt, s) of ``traffic`` on a deck that is in the modal state (ξ0, ξ'0) at step k0
    (the vehicles then in quasi-static equilibrium on the road under them), through the fused kernel, in
    blocks of at most ``block`` steps: yields (first step, ξ, ξ', p) with rows (n, m) for consecutive steps
    from k0 to k1 inclusive (p the modal load, so ξ'' = p − 2ζωξ' − ω²ξ). Memory is bounded by the block, so a
    long stretch (a deck that carries traffic for minutes) streams."""
    check_time_step(dt)
    settings = solver_settings(method, tol, max_iter, relax)
    vehicle = traffic.combined
    co = _coefficients(bridge, vehicle, vehicle_step_matrices(vehicle, dt), dt)
    m, nc, ns = bridge.omega.size, vehicle.n_contacts, 2 * vehicle.n_dof
    buf = kern.step_buffers(m, nc, ns)

    def inputs(lo: int, hi: int):
        X, y, S = batch_contact_kinematics([traffic], np.arange(lo, hi) * dt)
        Y = np.broadcast_to(y[:, None, :], X.shape)
        R, RD = _road_under_contacts([traffic], X, Y, S)
        on_deck = bridge.shapes.on_deck(X.ravel()).reshape(X.shape)
        Phi, Phix = _contact_shapes(bridge, X, Y, on_deck)(0, hi - lo)
        return Phi, Phix, S, R, RD

    Phi, _, _, R, RD = inputs(k0, k0 + 1)
    first = _allocate_outputs(1, 1, m, ns, nc)
    state = _initial_state(vehicle, co, Phi[:, 0], R, RD, first)
    state.xi[0], state.xi_dot[0] = np.asarray(xi0, float), np.asarray(xid0, float)
    yield k0, state.xi.copy(), state.xi_dot.copy(), state.p.copy()
    for lo in range(k0 + 1, k1 + 1, block):
        hi = min(k1 + 1, lo + block)
        Phi, Phix, S, R, RD = inputs(lo, hi)
        out = _allocate_outputs(1, hi - lo, m, ns, nc)
        step_in = kern.StepInputs(Phi=Phi, Phix=Phix, speed=np.ascontiguousarray(S), r=np.ascontiguousarray(R),
                                  rd=np.ascontiguousarray(RD), n_active=np.array([hi - lo]))
        kern.run_steps(co, step_in, state, out, settings, buf)
        _check_finite(out, dt)
        yield lo, out.xi[0], out.xi_dot[0], out.p[0]
