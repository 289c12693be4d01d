"""What crosses the bridge: vehicles, their paths along the deck and the road they ride."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import FieldError
from .kinematics import VehiclePath, reference_motion
from .roughness import RoadProfile, smooth_profile
from .vehicles import VehicleModel, combine

__all__ = ['Traffic', 'batch_contact_kinematics']


@dataclass(frozen=True)
class Traffic:
    """Vehicles, their paths along the deck and the road they ride."""

    vehicles: tuple[VehicleModel, ...]
    paths: tuple[VehiclePath, ...]
    road: RoadProfile = field(default_factory=smooth_profile)

    def __post_init__(self) -> None:
        if len(self.vehicles) == 0 or len(self.vehicles) != len(self.paths):
            raise FieldError("vehicles", "need one path per vehicle and at least one vehicle")

    @property
    def combined(self) -> VehicleModel:
        """All vehicles as one block-diagonal model (contacts in vehicle order)."""
        return combine(self.vehicles)

    def contact_kinematics(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Contact positions x (nt, nc) m, lateral positions y (nc,) m and speeds (nt, nc) m/s at times t (s)."""
        x, y, speed = batch_contact_kinematics([self], np.asarray(t, float))
        return x[0], y[0], speed[0]

    def road_inputs(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`contact_kinematics` at times t (s) and the road under each contact: x (nt, nc) m, y (nc,) m,
        speed (nt, nc) m/s, elevation r (nt, nc) m and its rate rd = slope · speed (nt, nc) m/s."""
        x, y, speed = self.contact_kinematics(t)
        yy = np.broadcast_to(y, x.shape)
        return x, y, speed, self.road.elevation(x, yy), self.road.slope(x, yy) * speed


def batch_contact_kinematics(traffics: list[Traffic], t: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact positions x (B, nt, nc) m, lateral positions y (B, nc) m and velocities dx/dt (B, nt, nc) m/s of
    traffics sharing their vehicle models, at times t (nt,) s; vectorised over the batch with the paths'
    own formula (``reference_motion``)."""
    vehicles = traffics[0].vehicles
    contact_x = np.concatenate([v.contact_x for v in vehicles])
    contact_y = np.concatenate([v.contact_y for v in vehicles])
    owner = np.repeat(np.arange(len(vehicles)), [v.n_contacts for v in vehicles])
    params = np.array([[(p.x0, p.speed, p.accel, p.y, p.t_start, p.sign) for p in tr.paths] for tr in traffics])
    x0, speed, accel, y0, t_start, sign = (params[:, owner, i][:, None, :] for i in range(6))    # (B, 1, nc)
    x_ref, v_ref = reference_motion(t[None, :, None], x0, speed, accel, t_start, sign)
    return x_ref + sign * contact_x, y0[:, 0] + sign[:, 0] * contact_y, v_ref
