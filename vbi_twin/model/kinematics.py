"""Prescribed vehicle motion along the deck: constant speed or constant acceleration, either way.

A ``forward`` vehicle drives +x, a ``reverse`` one −x (it enters at the far end, x = L). A vehicle model
is written in its own frame (contact_x + ahead of its reference point, contact_y + to its left); on the
deck a reverse vehicle is that frame turned 180° about z: its contact j is at
``(x_ref − contact_x[j], y − contact_y[j])``. Speeds are magnitudes; velocities (``positions``) are the
signed rate dx/dt, which is what the deck's convective term and the road rate ``slope · dx/dt`` need.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FieldError


@dataclass(frozen=True)
class VehiclePath:
    """Reference-point motion ``x(t) = x0 + v (t − t0) + a (t − t0)²/2`` for t ≥ t0 (m, s).

    Before ``t_start`` the vehicle waits at ``x0``; with a deceleration it stops (never reverses).
    ``y`` is the lateral offset of the vehicle centreline (m, + left of the deck). ``direction``
    ``forward`` drives +x, ``reverse`` drives −x: then ``x(t) = x0 − (v (t − t0) + a (t − t0)²/2)``
    (``speed`` and ``accel`` are along the direction of travel).
    """

    x0: float
    speed: float
    accel: float = 0.0
    y: float = 0.0
    t_start: float = 0.0
    direction: str = 'forward'

    def __post_init__(self) -> None:
        if not np.isfinite(self.speed) or self.speed < 0:
            raise FieldError("speed", f"must be >= 0 m/s, got {self.speed}")
        if self.speed == 0 and self.accel <= 0:
            raise FieldError("accel", "a vehicle starting at rest needs accel > 0 m/s²")
        for name in ("x0", "accel", "y", "t_start"):
            if not np.isfinite(getattr(self, name)):
                raise FieldError(name, f"must be finite, got {getattr(self, name)}")
        if self.direction not in DIRECTIONS:
            raise FieldError("direction", f"must be one of {', '.join(DIRECTIONS)}, got {self.direction!r}")

    @property
    def sign(self) -> float:
        """+1 for a forward vehicle (drives +x), −1 for a reverse one."""
        return direction_sign(self.direction)

    def positions(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference-point position x(t) (m) and velocity dx/dt (m/s, signed; 0 before the start)."""
        return reference_motion(t, self.x0, self.speed, self.accel, self.t_start, self.sign)

    def contact_positions(self, t: np.ndarray, contact_x: np.ndarray, contact_y: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Deck positions x (nt, nc) and y (nc,) (m) of contacts at ``contact_x``/``contact_y`` of the
        vehicle's own frame, at times t (s)."""
        x = self.position(np.asarray(t, float))
        return (np.asarray(x)[..., None] + self.sign * np.asarray(contact_x, float),
                self.y + self.sign * np.asarray(contact_y, float))

    def front_time_at(self, contact_x: np.ndarray, x: float) -> float:
        """First time (s) the front contact (largest ``contact_x``) reaches deck position ``x`` (m)."""
        return self.time_at(float(x) - self.sign * float(np.max(contact_x)))

    def position(self, t: np.ndarray) -> np.ndarray:
        """Reference-point position x(t), m."""
        return self.positions(t)[0]

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """Velocity dx/dt, m/s (negative for a reverse vehicle; 0 before the start)."""
        return self.positions(t)[1]

    def time_at(self, x: float) -> float:
        """First time the reference point reaches ``x`` (s); inf if it never does."""
        dx = self.sign * (x - self.x0)
        if dx <= 0:
            return self.t_start
        if self.accel == 0:
            return self.t_start + dx / self.speed
        disc = self.speed**2 + 2 * self.accel * dx
        if disc < 0:
            return float("inf")
        return self.t_start + (np.sqrt(disc) - self.speed) / self.accel


DIRECTIONS = ('forward', 'reverse')


def direction_sign(direction: str) -> float:
    """+1 for ``forward`` (drives +x), −1 for ``reverse``."""
    return -1.0 if direction == 'reverse' else 1.0


def reference_motion(t: np.ndarray, x0: np.ndarray | float, speed: np.ndarray | float,
                     accel: np.ndarray | float, t_start: np.ndarray | float, sign: np.ndarray | float = 1.0
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Position x (m) and velocity dx/dt (m/s) at times t (s) of paths with parameters broadcast against t
    (``sign`` +1 forward, −1 reverse; speed and accel along the direction of travel).

    The one formula of :class:`VehiclePath`, vectorised over times and over many paths at once
    (e.g. t of shape (1, nt, 1) against parameters of shape (B, 1, nc) for a batch of crossings).
    """
    t = np.asarray(t, float)
    accel = np.asarray(accel, float)
    tau = np.clip(t - t_start, 0.0, None)
    stop = np.where(accel < 0, speed / np.where(accel < 0, -accel, 1.0), np.inf)  # a decelerating path halts
    tau = np.minimum(tau, stop)
    x = x0 + sign * (speed * tau + 0.5 * accel * tau**2)
    v = np.where(t < t_start, 0.0, sign * (speed + accel * tau))
    return x, v


def entering_path(contact_x: np.ndarray, speed: float, accel: float = 0.0, y: float = 0.0,
                  t_start: float = 0.0, direction: str = 'forward', deck_length: float = 0.0) -> VehiclePath:
    """Path whose front contact is at the entering end at ``t_start``: x = 0 forward, x = ``deck_length``
    (m) reverse."""
    sign = direction_sign(direction)
    entry = deck_length if sign < 0 else 0.0
    return VehiclePath(x0=entry - sign * float(np.max(contact_x)), speed=speed, accel=accel, y=y,
                       t_start=t_start, direction=direction)


def entry_time(path: VehiclePath, contact_x: np.ndarray, deck_length: float) -> float:
    """Time (s) at which the front contact reaches the entering end (x = 0 forward, ``deck_length`` reverse)."""
    return path.front_time_at(contact_x, deck_length if path.sign < 0 else 0.0)


def crossing_duration(path: VehiclePath, contact_x: np.ndarray, deck_length: float) -> float:
    """Time (s) at which the rearmost contact leaves the far end of the deck (x = L forward, 0 reverse)."""
    exit_x = deck_length if path.sign > 0 else 0.0
    t = path.time_at(exit_x - path.sign * float(np.min(contact_x)))
    if not np.isfinite(t):
        raise FieldError("accel", "the vehicle stops on the deck; give simulation.duration explicitly")
    return t


def off_deck_position(path: VehiclePath, contact_x: np.ndarray, deck_length: float) -> float:
    """Reference position (m) at which the rearmost contact leaves the far end (x = L forward, 0 reverse)."""
    exit_x = deck_length if path.sign > 0 else 0.0
    return float(exit_x - path.sign * float(np.min(contact_x)))


def past_position(xs: np.ndarray, x: float) -> np.ndarray:
    """Indices of the recorded reference positions ``xs`` (m) at or past ``x`` in the direction they run
    (increasing: xs ≥ x; decreasing, a reverse vehicle: xs ≤ x); non-finite samples never."""
    xs = np.asarray(xs, float)
    finite = np.flatnonzero(np.isfinite(xs))
    sign = -1.0 if finite.size > 1 and xs[finite[-1]] < xs[finite[0]] else 1.0
    return np.flatnonzero(np.isfinite(xs) & (sign * xs >= sign * x))
