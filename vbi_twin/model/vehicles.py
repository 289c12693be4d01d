"""Vehicle models as linear multi-body systems riding on contact springs.

Every vehicle is ``M d'' + C d' + K d = Lᵀ F`` with its DOFs measured from the static equilibrium
on rigid smooth ground (z up). ``K``/``C`` are internal (suspensions); the contact (tyre or
suspension-to-road) springs ``k_contact``/``c_contact`` connect the point ``L @ d`` above each
contact to the road surface ``u`` (deck + roughness): the dynamic contact force on the vehicle
(upward, N) is ``F = k (u − L d) + c (u' − L d')``. The deck carries ``P0 + F`` downward, with
``P0`` the static load of the contact. Pitch DOFs are nose-up positive (a point ``x`` ahead of the
centre of mass moves ``z + x·θ``); roll DOFs lift the left side (+y moves ``z + y·φ``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg

from ..errors import FieldError

STANDARD_GRAVITY = 9.80665  # m/s²


@dataclass(frozen=True)
class VehicleModel:
    """A linear vehicle: internal matrices, contacts and static wheel loads (SI units)."""

    name: str
    dof_names: tuple[str, ...]
    M: np.ndarray                 # (nd, nd) kg, kg·m²
    C: np.ndarray                 # (nd, nd)
    K: np.ndarray                 # (nd, nd)
    L: np.ndarray                 # (nc, nd) sprung point above each contact
    k_contact: np.ndarray         # (nc,) N/m
    c_contact: np.ndarray         # (nc,) N·s/m
    contact_x: np.ndarray         # (nc,) m, + forward of the reference point
    contact_y: np.ndarray         # (nc,) m, + left of the centreline
    static_load: np.ndarray       # (nc,) N, downward on the deck
    contact_names: tuple[str, ...]
    body_dofs: dict[str, int] = field(default_factory=dict)  # 'bounce', 'pitch', 'roll' -> DOF index
    kind: str = ""

    @property
    def n_dof(self) -> int:
        return int(self.M.shape[0])

    @property
    def n_contacts(self) -> int:
        return int(self.L.shape[0])

    @property
    def weight(self) -> float:
        """Total weight carried by the contacts, N."""
        return float(self.static_load.sum())

    def frequencies_hz(self) -> np.ndarray:
        """Natural frequencies on rigid ground (contact springs included), Hz, ascending."""
        if self.n_dof == 0:
            return np.zeros(0)
        Kt = self.K + self.L.T @ (self.k_contact[:, None] * self.L)
        w2 = scipy.linalg.eigh(Kt, self.M, eigvals_only=True)
        return np.sqrt(np.clip(w2, 0.0, None)) / (2 * np.pi)


def _check_positive(name: str, value: float, allow_zero: bool = False) -> float:
    value = float(value)
    ok = value >= 0 if allow_zero else value > 0
    if not np.isfinite(value) or not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise FieldError(name, f"must be finite and {bound}, got {value}")
    return value


def _build(name: str, kind: str, dof_names: Sequence[str], M, C, K, L, k, c, cx, cy, contact_names,
           vertical_mass, body_dofs, gravity: float) -> VehicleModel:
    """Assemble a VehicleModel, computing static loads from equilibrium on rigid ground."""
    M = np.atleast_2d(np.asarray(M, float))
    C = np.atleast_2d(np.asarray(C, float))
    K = np.atleast_2d(np.asarray(K, float))
    L = np.atleast_2d(np.asarray(L, float))
    k = np.asarray(k, float)
    c = np.asarray(c, float)
    Kt = K + L.T @ (k[:, None] * L)
    d_static = np.linalg.solve(Kt, -gravity * np.asarray(vertical_mass, float))
    P0 = -k * (L @ d_static)
    return VehicleModel(name=name, dof_names=tuple(dof_names), M=M, C=C, K=K, L=L, k_contact=k,
                        c_contact=c, contact_x=np.asarray(cx, float), contact_y=np.asarray(cy, float),
                        static_load=P0, contact_names=tuple(contact_names), body_dofs=dict(body_dofs),
                        kind=kind)


def moving_forces(loads: Sequence[float], x_offsets: Sequence[float] | None = None,
                  y_offsets: Sequence[float] | None = None, name: str = "moving_force") -> VehicleModel:
    """Constant downward forces (N) at fixed offsets: no vehicle DOFs."""
    P = np.atleast_1d(np.asarray(loads, float))
    for i, p in enumerate(P):
        _check_positive(f"loads[{i}]", p)
    nc = P.size
    cx = np.zeros(nc) if x_offsets is None else np.asarray(x_offsets, float)
    cy = np.zeros(nc) if y_offsets is None else np.asarray(y_offsets, float)
    if cx.shape != (nc,) or cy.shape != (nc,):
        raise FieldError("x_offsets" if cx.shape != (nc,) else "y_offsets", "needs one value per load")
    z = np.zeros((0, 0))
    return VehicleModel(name=name, dof_names=(), M=z, C=z, K=z, L=np.zeros((nc, 0)), k_contact=np.zeros(nc),
                        c_contact=np.zeros(nc), contact_x=cx, contact_y=cy, static_load=P,
                        contact_names=tuple(f"load_{i + 1}" for i in range(nc)), kind="moving_force")


def sprung_mass(mass: float, k: float, c: float = 0.0, gravity: float = STANDARD_GRAVITY,
                name: str = "sprung_mass") -> VehicleModel:
    """A single mass on one spring–dashpot riding the deck."""
    _check_positive("mass", mass), _check_positive("k", k), _check_positive("c", c, True)
    return _build(name, "sprung_mass", ["bounce"], [[mass]], [[0.0]], [[0.0]], [[1.0]], [k], [c], [0.0],
                  [0.0], ["wheel"], [mass], {"bounce": 0}, gravity)


def quarter_car(sprung: float, unsprung: float, k_suspension: float, c_suspension: float, k_tyre: float,
                c_tyre: float = 0.0, gravity: float = STANDARD_GRAVITY, name: str = "quarter_car") -> VehicleModel:
    """Sprung body on a suspension over an unsprung wheel mass on a tyre spring."""
    for n_, v_ in (("sprung", sprung), ("unsprung", unsprung), ("k_suspension", k_suspension),
                   ("k_tyre", k_tyre)):
        _check_positive(n_, v_)
    _check_positive("c_suspension", c_suspension, True), _check_positive("c_tyre", c_tyre, True)
    ks, cs = k_suspension, c_suspension
    return _build(name, "quarter_car", ["bounce", "wheel"], np.diag([sprung, unsprung]),
                  [[cs, -cs], [-cs, cs]], [[ks, -ks], [-ks, ks]], [[0.0, 1.0]], [k_tyre], [c_tyre], [0.0],
                  [0.0], ["wheel"], [sprung, unsprung], {"bounce": 0}, gravity)


def half_car_massless(mass: float, pitch_inertia: float, k_rear: float, k_front: float, a_rear: float,
                      a_front: float, c_rear: float = 0.0, c_front: float = 0.0,
                      gravity: float = STANDARD_GRAVITY, name: str = "half_car") -> VehicleModel:
    """Rigid body (bounce, pitch) on two spring–dashpots whose lower ends ride the deck.

    The Lin & Trethewey (1990) vehicle of the paper's Tab. 1: contacts ordered (rear, front);
    ``a_rear``/``a_front`` are the axle distances behind/ahead of the centre of mass (m).
    """
    for n_, v_ in (("mass", mass), ("pitch_inertia", pitch_inertia), ("k_rear", k_rear),
                   ("k_front", k_front), ("a_rear", a_rear), ("a_front", a_front)):
        _check_positive(n_, v_)
    _check_positive("c_rear", c_rear, True), _check_positive("c_front", c_front, True)
    z2 = np.zeros((2, 2))
    return _build(name, "half_car_massless", ["bounce", "pitch"], np.diag([mass, pitch_inertia]), z2, z2,
                  [[1.0, -a_rear], [1.0, a_front]], [k_rear, k_front], [c_rear, c_front], [-a_rear, a_front],
                  [0.0, 0.0], ["rear", "front"], [mass, 0.0], {"bounce": 0, "pitch": 1}, gravity)


def half_car(body_mass: float, pitch_inertia: float, wheel_masses: Sequence[float],
             k_suspension: Sequence[float], c_suspension: Sequence[float], k_tyre: Sequence[float],
             c_tyre: Sequence[float], a_rear: float, a_front: float, gravity: float = STANDARD_GRAVITY,
             name: str = "half_car_wheels") -> VehicleModel:
    """Bounce–pitch body on suspensions over two wheel masses on tyres; contacts (rear, front)."""
    mw = np.asarray(wheel_masses, float)
    ks, cs, kt, ct = (np.asarray(a, float) for a in (k_suspension, c_suspension, k_tyre, c_tyre))
    for n_, arr in (("wheel_masses", mw), ("k_suspension", ks), ("k_tyre", kt)):
        if arr.shape != (2,) or np.any(arr <= 0):
            raise FieldError(n_, f"needs two positive values (rear, front), got {arr.tolist()}")
    for n_, v_ in (("body_mass", body_mass), ("pitch_inertia", pitch_inertia), ("a_rear", a_rear),
                   ("a_front", a_front)):
        _check_positive(n_, v_)
    x = np.array([-a_rear, a_front])
    # body point above wheel j: z + x_j θ; DOFs [z, θ, w_rear, w_front]
    B = np.zeros((2, 4))
    B[:, 0] = 1.0
    B[:, 1] = x
    B[0, 2] = B[1, 3] = -1.0  # suspension stroke = body point − wheel
    K = B.T @ (ks[:, None] * B)
    C = B.T @ (cs[:, None] * B)
    L = np.array([[0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    return _build(name, "half_car", ["bounce", "pitch", "wheel_rear", "wheel_front"],
                  np.diag([body_mass, pitch_inertia, mw[0], mw[1]]), C, K, L, kt, ct, x, [0.0, 0.0],
                  ["rear", "front"], [body_mass, 0.0, mw[0], mw[1]], {"bounce": 0, "pitch": 1}, gravity)


def _per_axle(name: str, value: float | Sequence[float], n: int, allow_zero: bool = False) -> np.ndarray:
    """One value for every axle, or n values (front to rear); FieldError naming ``name`` otherwise."""
    arr = np.atleast_1d(np.asarray(value, float))
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    if arr.shape != (n,):
        raise FieldError(name, f"needs 1 value (every axle) or {n} (one per axle, front to rear), got {arr.size}")
    bad = ~np.isfinite(arr) | ((arr < 0) if allow_zero else (arr <= 0))
    if np.any(bad):
        raise FieldError(name, f"must be finite and {'>= 0' if allow_zero else '> 0'}, got {arr.tolist()}")
    return arr


TRUCK_AXLES = (2, 6)          # axle counts of the pitch-plane truck
TRUCK_GYRATION = 0.3          # default pitch radius of gyration / the front-to-rear axle distance


def truck(axle_loads: Sequence[float], axle_spacing: Sequence[float], wheel_masses: float | Sequence[float],
          k_suspension: float | Sequence[float], k_tyre: float | Sequence[float],
          c_suspension: float | Sequence[float] = 0.0, c_tyre: float | Sequence[float] = 0.0,
          pitch_inertia: float | None = None, gravity: float = STANDARD_GRAVITY, name: str = "truck") -> VehicleModel:
    """Pitch-plane truck: a rigid body (bounce, pitch) on 2–6 axles, each an unsprung mass on a suspension
    spring–damper above and a tyre spring–damper below (DOFs: bounce, pitch, axle_1 … axle_n).

    ``axle_loads`` (N, front to rear) are the static loads the axles put on the road; ``axle_spacing`` (m) the
    n − 1 distances between consecutive axles, front to rear. The body mass is Σ axle_loads / g − Σ wheel
    masses, its centre of mass where the suspension forces ``axle_load − g·wheel_mass`` balance (the reference
    point, contact_x relative to it). With three or more axles the springs alone would share the load in their
    own way (statically indeterminate); here the suspension preloads are those of the stated axle loads (a
    load-levelling suspension), so ``static_load`` is ``axle_loads`` exactly. ``pitch_inertia`` (kg·m²) defaults
    to body mass × (0.3 × front-to-rear axle distance)². Per-axle values take one number or one per axle.
    """
    P = np.atleast_1d(np.asarray(axle_loads, float))
    n = P.size
    if not TRUCK_AXLES[0] <= n <= TRUCK_AXLES[1]:
        raise FieldError("axle_loads", f"needs {TRUCK_AXLES[0]} to {TRUCK_AXLES[1]} values (one per axle), got {n}")
    if np.any(~np.isfinite(P) | (P <= 0)):
        raise FieldError("axle_loads", f"must be finite and > 0 N, got {P.tolist()}")
    gaps = np.atleast_1d(np.asarray(axle_spacing, float))
    if gaps.shape != (n - 1,) or np.any(~np.isfinite(gaps) | (gaps <= 0)):
        raise FieldError("axle_spacing", f"needs {n - 1} distances > 0 m (one per pair of axles, front to rear), "
                                         f"got {gaps.tolist()}")
    if not (np.isfinite(gravity) and gravity > 0):
        raise FieldError("gravity", f"a truck is defined by its axle loads and needs gravity > 0, got {gravity}")
    mw = _per_axle("wheel_masses", wheel_masses, n)
    ks, kt = _per_axle("k_suspension", k_suspension, n), _per_axle("k_tyre", k_tyre, n)
    cs, ct = _per_axle("c_suspension", c_suspension, n, True), _per_axle("c_tyre", c_tyre, n, True)
    sprung = P - gravity * mw                         # suspension force of each axle at rest, N
    if np.any(sprung <= 0):
        j = int(np.argmax(sprung <= 0))
        raise FieldError(f"wheel_masses[{j}]", f"weighs {gravity * mw[j]:.6g} N, not less than its axle load "
                                                f"{P[j]:.6g} N: the body would hang from the axle")
    body = float(sprung.sum() / gravity)
    behind_front = np.concatenate([[0.0], np.cumsum(gaps)])  # m, each axle behind the front one
    x = -(behind_front - float(sprung @ behind_front / sprung.sum()))   # m, + ahead of the centre of mass
    if pitch_inertia is None:
        pitch_inertia = body * (TRUCK_GYRATION * float(behind_front[-1]))**2
    _check_positive("pitch_inertia", pitch_inertia)
    B = np.zeros((n, n + 2))
    B[:, 0], B[:, 1] = 1.0, x
    B[np.arange(n), 2 + np.arange(n)] = -1.0          # suspension stroke = body point above the axle − axle
    L = np.zeros((n, n + 2))
    L[np.arange(n), 2 + np.arange(n)] = 1.0
    names = tuple(f"axle_{j + 1}" for j in range(n))
    model = _build(name, "truck", ("bounce", "pitch") + names, np.diag(np.concatenate([[body, pitch_inertia], mw])),
                   B.T @ (cs[:, None] * B), B.T @ (ks[:, None] * B), L, kt, ct, x, np.zeros(n), names,
                   np.concatenate([[body, 0.0], mw]), {"bounce": 0, "pitch": 1}, gravity)
    return replace(model, static_load=P.copy())


SEMITRAILER_TRACTOR_AXLES = (2, 3)    # tractor axles of the tractor–semitrailer
SEMITRAILER_TRAILER_AXLES = (1, 3)    # trailer axles


def tractor_semitrailer(axle_loads: Sequence[float], axle_spacing: Sequence[float], tractor_axles: int,
                        kingpin_x: float, tractor_mass: float, wheel_masses: float | Sequence[float],
                        k_suspension: float | Sequence[float], k_tyre: float | Sequence[float],
                        c_suspension: float | Sequence[float] = 0.0, c_tyre: float | Sequence[float] = 0.0,
                        tractor_pitch_inertia: float | None = None, trailer_pitch_inertia: float | None = None,
                        gravity: float = STANDARD_GRAVITY, name: str = "tractor_semitrailer") -> VehicleModel:
    """Tractor and semitrailer: two pitch-plane bodies joined by a hinge (the fifth wheel, free in pitch,
    rigid vertically), on 2–3 tractor and 1–3 trailer axles, each an unsprung mass between suspension and tyre.

    DOFs: tractor bounce and pitch, trailer pitch (the trailer's bounce follows from the hinge), axle_1 …
    axle_n front to rear; reference point the tractor's centre of mass. ``axle_loads`` (N) and ``axle_spacing``
    (m) run front to rear over all axles (the first ``tractor_axles`` are the tractor's); ``kingpin_x`` (m) is
    the hinge behind the front axle; ``tractor_mass`` (kg) the tractor body's sprung mass. From the statics:
    the kingpin load is the tractor's suspension forces less its weight, the trailer body mass is its
    suspension forces plus the kingpin load over g, and each body's centre of mass is where its moments balance.
    Suspension preloads are those of the stated loads (``static_load`` = ``axle_loads``). Pitch inertias default
    to mass × (0.3 × the body's axle-to-hinge extent)².
    """
    P = np.atleast_1d(np.asarray(axle_loads, float))
    n, n1 = P.size, int(tractor_axles)
    if n1 != tractor_axles or not SEMITRAILER_TRACTOR_AXLES[0] <= n1 <= SEMITRAILER_TRACTOR_AXLES[1]:
        raise FieldError("tractor_axles", f"must be 2 or 3, got {tractor_axles}")
    if not SEMITRAILER_TRAILER_AXLES[0] <= n - n1 <= SEMITRAILER_TRAILER_AXLES[1]:
        raise FieldError("axle_loads", f"needs {n1 + 1} to {n1 + 3} values (the tractor's {n1} axles, then 1 to 3 "
                                       f"trailer axles), got {n}")
    if np.any(~np.isfinite(P) | (P <= 0)):
        raise FieldError("axle_loads", f"must be finite and > 0 N, got {P.tolist()}")
    gaps = np.atleast_1d(np.asarray(axle_spacing, float))
    if gaps.shape != (n - 1,) or np.any(~np.isfinite(gaps) | (gaps <= 0)):
        raise FieldError("axle_spacing", f"needs {n - 1} distances > 0 m (front to rear), got {gaps.tolist()}")
    if not (np.isfinite(gravity) and gravity > 0):
        raise FieldError("gravity", f"a tractor–semitrailer is defined by its axle loads and needs gravity > 0, "
                                    f"got {gravity}")
    behind = np.concatenate([[0.0], np.cumsum(gaps)])          # m behind the front axle
    if not 0 < kingpin_x < behind[n1]:
        raise FieldError("kingpin_x", f"must lie between the front axle (0 m) and the first trailer axle "
                                      f"({behind[n1]:g} m behind it), got {kingpin_x}")
    _check_positive("tractor_mass", tractor_mass)
    mw = _per_axle("wheel_masses", wheel_masses, n)
    ks, kt = _per_axle("k_suspension", k_suspension, n), _per_axle("k_tyre", k_tyre, n)
    cs, ct = _per_axle("c_suspension", c_suspension, n, True), _per_axle("c_tyre", c_tyre, n, True)
    S = P - gravity * mw
    if np.any(S <= 0):
        j = int(np.argmax(S <= 0))
        raise FieldError(f"wheel_masses[{j}]", f"weighs {gravity * mw[j]:.6g} N, not less than its axle load "
                                                f"{P[j]:.6g} N")
    x = -behind                                                # + ahead of the front axle, for now
    xh = -float(kingpin_x)
    kingpin = float(S[:n1].sum() - gravity * tractor_mass)     # N, down on the tractor
    if kingpin <= 0:
        raise FieldError("tractor_mass", f"leaves no load on the kingpin: the tractor axles carry "
                                         f"{S[:n1].sum() / gravity:.6g} kg of sprung mass (got {tractor_mass})")
    trailer_mass = float((S[n1:].sum() + kingpin) / gravity)
    x1 = float((S[:n1] @ x[:n1] - kingpin * xh) / (gravity * tractor_mass))
    x2 = float((S[n1:] @ x[n1:] + kingpin * xh) / (gravity * trailer_mass))
    J1 = tractor_pitch_inertia if tractor_pitch_inertia is not None else \
        tractor_mass * (TRUCK_GYRATION * float(kingpin_x))**2
    J2 = trailer_pitch_inertia if trailer_pitch_inertia is not None else \
        trailer_mass * (TRUCK_GYRATION * float(behind[-1] - kingpin_x))**2
    _check_positive("tractor_pitch_inertia", J1), _check_positive("trailer_pitch_inertia", J2)
    # full coordinates u = [z1, θ1, z2, θ2, w_1..w_n] = T q, q = [z1, θ1, θ2, w_1..w_n]: the hinge
    # z1 + (xh − x1) θ1 = z2 + (xh − x2) θ2
    T = np.zeros((n + 4, n + 3))
    T[0, 0] = T[1, 1] = T[3, 2] = 1.0
    T[2, 0], T[2, 1], T[2, 2] = 1.0, xh - x1, -(xh - x2)
    T[4:, 3:] = np.eye(n)
    B = np.zeros((n, n + 4))                                   # suspension strokes in full coordinates
    B[:n1, 0], B[:n1, 1] = 1.0, x[:n1] - x1
    B[n1:, 2], B[n1:, 3] = 1.0, x[n1:] - x2
    B[np.arange(n), 4 + np.arange(n)] = -1.0
    Br = B @ T
    Mf = np.diag(np.concatenate([[tractor_mass, J1, trailer_mass, J2], mw]))
    L = np.zeros((n, n + 3))
    L[np.arange(n), 3 + np.arange(n)] = 1.0
    names = tuple(f"axle_{j + 1}" for j in range(n))
    model = _build(name, "tractor_semitrailer", ("bounce", "pitch", "trailer_pitch") + names, T.T @ Mf @ T,
                   Br.T @ (cs[:, None] * Br), Br.T @ (ks[:, None] * Br), L, kt, ct, x - x1, np.zeros(n), names,
                   T.T @ np.concatenate([[tractor_mass, 0.0, trailer_mass, 0.0], mw]), {"bounce": 0, "pitch": 1},
                   gravity)
    return replace(model, static_load=P.copy())


def _full_car_corners(a_rear: float, a_front: float, half_track: float) -> tuple[np.ndarray, np.ndarray]:
    """Corner positions ordered (rear-left, rear-right, front-left, front-right)."""
    x = np.array([-a_rear, -a_rear, a_front, a_front])
    y = np.array([half_track, -half_track, half_track, -half_track])
    return x, y


CORNER_NAMES = ("rear_left", "rear_right", "front_left", "front_right")


def full_car_3dof(mass: float, pitch_inertia: float, roll_inertia: float, k_wheel: float | Sequence[float],
                  a_rear: float, a_front: float, half_track: float, c_wheel: float | Sequence[float] = 0.0,
                  gravity: float = STANDARD_GRAVITY, name: str = "full_car_3dof") -> VehicleModel:
    """Rigid body with bounce, pitch and roll on four massless wheel springs (the lab vehicle)."""
    for n_, v_ in (("mass", mass), ("pitch_inertia", pitch_inertia), ("roll_inertia", roll_inertia),
                   ("a_rear", a_rear), ("a_front", a_front), ("half_track", half_track)):
        _check_positive(n_, v_)
    k = np.broadcast_to(np.asarray(k_wheel, float), (4,)).copy()
    c = np.broadcast_to(np.asarray(c_wheel, float), (4,)).copy()
    if np.any(k <= 0) or np.any(c < 0):
        raise FieldError("k_wheel", "must be > 0 N/m and c_wheel >= 0 N·s/m")
    x, y = _full_car_corners(a_rear, a_front, half_track)
    L = np.column_stack([np.ones(4), x, y])
    z3 = np.zeros((3, 3))
    return _build(name, "full_car_3dof", ["bounce", "pitch", "roll"],
                  np.diag([mass, pitch_inertia, roll_inertia]), z3, z3, L, k, c, x, y, CORNER_NAMES,
                  [mass, 0.0, 0.0], {"bounce": 0, "pitch": 1, "roll": 2}, gravity)


def full_car_7dof(body_mass: float, pitch_inertia: float, roll_inertia: float,
                  wheel_masses: float | Sequence[float], k_suspension: float | Sequence[float],
                  c_suspension: float | Sequence[float], k_tyre: float | Sequence[float],
                  c_tyre: float | Sequence[float], a_rear: float, a_front: float, half_track: float,
                  gravity: float = STANDARD_GRAVITY, name: str = "full_car_7dof") -> VehicleModel:
    """The paper's Fig. 1: body bounce, pitch, roll and four wheel masses on tyres."""
    for n_, v_ in (("body_mass", body_mass), ("pitch_inertia", pitch_inertia),
                   ("roll_inertia", roll_inertia), ("a_rear", a_rear), ("a_front", a_front),
                   ("half_track", half_track)):
        _check_positive(n_, v_)
    mw, ks, cs, kt, ct = (np.broadcast_to(np.asarray(a, float), (4,)).copy()
                          for a in (wheel_masses, k_suspension, c_suspension, k_tyre, c_tyre))
    for n_, arr in (("wheel_masses", mw), ("k_suspension", ks), ("k_tyre", kt)):
        if np.any(arr <= 0):
            raise FieldError(n_, f"must be > 0, got {arr.tolist()}")
    x, y = _full_car_corners(a_rear, a_front, half_track)
    B = np.zeros((4, 7))
    B[:, 0], B[:, 1], B[:, 2] = 1.0, x, y
    B[np.arange(4), 3 + np.arange(4)] = -1.0
    K = B.T @ (ks[:, None] * B)
    C = B.T @ (cs[:, None] * B)
    L = np.zeros((4, 7))
    L[np.arange(4), 3 + np.arange(4)] = 1.0
    return _build(name, "full_car_7dof", ["bounce", "pitch", "roll"] + [f"wheel_{n}" for n in CORNER_NAMES],
                  np.diag(np.concatenate([[body_mass, pitch_inertia, roll_inertia], mw])), C, K, L, kt, ct,
                  x, y, CORNER_NAMES, np.concatenate([[body_mass, 0.0, 0.0], mw]),
                  {"bounce": 0, "pitch": 1, "roll": 2}, gravity)


# The laboratory vehicle of Sec. 3.2 / Tab. 4 (docs/paper.md). Mass: empty 0.288 kg + 4 × 0.1016 kg counterweight
# (batteries and IMU included in the empty mass). With the Fig. 6 dimensions read as wheelbase 0.08 m split
# 0.03 (rear) / 0.05 (front) and track 0.08 m, the 3-DOF model gives 8.65 / 21.90 / 29.87 Hz, the paper's
# simplified-model frequencies (test_vehicles), and the rear wheels carry the larger share (5/8) of the weight.
LAB_EMPTY_MASS = 0.288
LAB_COUNTERWEIGHT = 4 * 0.1016
LAB_WHEEL_STIFFNESS = 550.48
LAB_PITCH_INERTIA = 2e-4
LAB_ROLL_INERTIA = 1e-4
LAB_HALF_TRACK = 0.04
LAB_WHEELBASE = 0.08
LAB_A_REAR = 0.03  # m, rear axle behind the centre of mass


def lab_vehicle(gravity: float = STANDARD_GRAVITY, name: str = "lab_vehicle") -> VehicleModel:
    """The paper's 3-DOF laboratory vehicle (bounce, pitch, roll on four 550.48 N/m wheels)."""
    return full_car_3dof(LAB_EMPTY_MASS + LAB_COUNTERWEIGHT, LAB_PITCH_INERTIA,
                         LAB_ROLL_INERTIA, LAB_WHEEL_STIFFNESS, LAB_A_REAR, LAB_WHEELBASE - LAB_A_REAR,
                         LAB_HALF_TRACK, gravity=gravity, name=name)


def combine(vehicles: Sequence[VehicleModel]) -> VehicleModel:
    """Block-diagonal union of several vehicles (contacts concatenated in order)."""
    if len(vehicles) == 1:
        return vehicles[0]
    M = scipy.linalg.block_diag(*[v.M for v in vehicles]) if any(v.n_dof for v in vehicles) else np.zeros((0, 0))
    C = scipy.linalg.block_diag(*[v.C for v in vehicles]) if M.size else M
    K = scipy.linalg.block_diag(*[v.K for v in vehicles]) if M.size else M
    nd = M.shape[0]
    L = np.zeros((sum(v.n_contacts for v in vehicles), nd))
    r = c0 = 0
    for v in vehicles:
        L[r:r + v.n_contacts, c0:c0 + v.n_dof] = v.L
        r += v.n_contacts
        c0 += v.n_dof
    cat = np.concatenate
    return VehicleModel(
        name="+".join(v.name for v in vehicles),
        dof_names=tuple(f"{v.name}.{d}" for v in vehicles for d in v.dof_names), M=M, C=C, K=K, L=L,
        k_contact=cat([v.k_contact for v in vehicles]), c_contact=cat([v.c_contact for v in vehicles]),
        contact_x=cat([v.contact_x for v in vehicles]), contact_y=cat([v.contact_y for v in vehicles]),
        static_load=cat([v.static_load for v in vehicles]),
        contact_names=tuple(f"{v.name}.{n}" for v in vehicles for n in v.contact_names), kind="combined")
