"""Settings of the modal Kalman filter (:mod:`vbi_twin.model.kalman`), in a module of their own so that
the command line can show their defaults without loading numba and scipy.stats."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_DYNAMIC_BAND = 0.3   # dynamic modes: f < 0.3·sample rate (60 % of Nyquist, inside an IMU's flat band)
DEFAULT_BIAS_STD = 0.1       # m/s², prior std of a sensor's bias (MEMS zero-g offsets: 0.02–0.5 m/s²)
DEFAULT_BIAS_WALK = 3e-4     # m/s²/√s, its random walk (drift)


@dataclass(frozen=True)
class NoiseSettings:
    """Filter tuning (SI units).

    contact_noise_rel: std of an unmodelled force at each contact of the twin's vehicles, held over one
    filter step, relative to the contact's static load (it enters the modes through the mode shapes under
    the wheel, so it lives where the vehicle is); load_noise_rel / load_noise_abs: std of an unmodelled
    modal load on every mode at all times, held over one filter step, relative to each mode's peak twin
    load and absolute (m/s² of modal acceleration load); scale_std: prior std of
    each load scale (1 = the twin's vehicle); scale_walk: random-walk std of a load scale (1/√s);
    residual_walk: random-walk std of a modal load residual per dynamic mode (m/s²/√s, 0 = no residual
    states); initial_accel_std: prior std of the initial modal state, as a deck acceleration (m/s²);
    bias_std: prior std of a constant bias per fused sensor (m/s², the sensor's reading at rest minus g:
    offset, scale error on g, local g; 0 = no bias states), bias_walk: its random-walk std (m/s²/√s, a slow
    drift).
    """

    contact_noise_rel: float = 0.05
    load_noise_rel: float = 0.03
    load_noise_abs: float = 0.0
    scale_std: float = 0.3
    scale_walk: float = 0.05
    residual_walk: float = 0.0
    initial_accel_std: float = 0.01
    bias_std: float = DEFAULT_BIAS_STD
    bias_walk: float = DEFAULT_BIAS_WALK

    def validate(self) -> None:
        """FieldError naming the bad setting."""
        from vbi_twin.errors import FieldError
        for name in ('contact_noise_rel', 'load_noise_rel', 'load_noise_abs', 'scale_walk', 'residual_walk',
                     'bias_std', 'bias_walk'):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0 <= value <= 1e6):
                raise FieldError(name, f'must be in [0, 1e6], got {value}')
        for name in ('scale_std', 'initial_accel_std'):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0 < value <= 1e6):
                raise FieldError(name, f'must be in (0, 1e6], got {value}')
