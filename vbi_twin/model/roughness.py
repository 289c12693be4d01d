"""Road roughness profiles: smooth, ISO 8608 classes A–H (seeded random), or from a file.

A profile holds one elevation track per lateral line ``tracks_y``; a contact rides the track nearest
to its lateral position. Elevation is positive upward (m). Outside the sampled range the road is flat
(elevation of the end sample). The slope for the convective rate ``r' = v · dr/dx`` is the derivative
of the same interpolant that gives the elevation.

Samples from a file are joined piecewise-linearly by default (ramps, planks, steps and bumps are
written as a few points: a spline through them would overshoot at the kinks); ``pchip`` (monotone
C¹ cubic) and ``cubic`` (C² spline) suit smooth measured profiles. ISO 8608 profiles are sampled on a
fine grid and interpolated with the C² cubic spline.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..bounded import checked_file
from ..errors import FieldError

if TYPE_CHECKING:   # scipy.interpolate is imported only when a rough road is built (start-up time)
    from scipy.interpolate import BSpline, CubicSpline, PchipInterpolator

    Interpolant = BSpline | CubicSpline | PchipInterpolator   # callable as f(x, nu): value (nu = 0), slope (nu = 1)

# ISO 8608:2016, geometric-mean displacement PSD Gd(n0) at n0 = 0.1 cycle/m, waviness w = 2 (m³)
ISO8608_GD = {c: 16e-6 * 4**i for i, c in enumerate("ABCDEFGH")}
ISO8608_N0 = 0.1

INTERPOLATIONS = ('linear', 'pchip', 'cubic')
_MIN_SAMPLES = {'linear': 2, 'pchip': 2, 'cubic': 4}


@dataclass(frozen=True)
class RoadProfile:
    """Elevation tracks r(x) (m) at lateral positions ``tracks_y`` (m); ``tracks`` None means smooth."""

    tracks_y: np.ndarray
    tracks: Sequence[Interpolant] | None
    x_range: tuple[float, float] = (-np.inf, np.inf)
    label: str = "smooth"

    @property
    def is_smooth(self) -> bool:
        """Whether the road is flat (no tracks)."""
        return self.tracks is None

    def track_index(self, y: np.ndarray) -> np.ndarray:
        """Index of the track nearest to each lateral position y (m)."""
        y = np.asarray(y, float)
        return np.argmin(np.abs(y[..., None] - self.tracks_y), axis=-1)

    def _eval(self, x: np.ndarray, y: np.ndarray, nu: int) -> np.ndarray:
        x = np.asarray(x, float)
        out = np.zeros(np.broadcast_shapes(x.shape, np.shape(y)))
        if self.tracks is None:
            return out
        xb, yb = np.broadcast_arrays(x, y)
        xc = np.clip(xb, *self.x_range)
        idx = self.track_index(yb)
        for j, track in enumerate(self.tracks):
            sel = idx == j
            if np.any(sel):
                out[sel] = track(xc[sel], nu)
        if nu:
            out[(xb < self.x_range[0]) | (xb > self.x_range[1])] = 0.0
        return out

    def elevation(self, x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
        """Road elevation r(x), m, at points (x, y)."""
        return self._eval(x, y, 0)

    def slope(self, x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
        """dr/dx (m/m) at points (x, y)."""
        return self._eval(x, y, 1)


def smooth_profile() -> RoadProfile:
    """A flat road."""
    return RoadProfile(tracks_y=np.zeros(1), tracks=None)


def iso8608_profile(road_class: str, x_start: float, x_end: float, seed: int,
                    tracks_y: Sequence[float] = (0.0,), n_min: float = 0.011, n_max: float = 2.83,
                    n_harmonics: int = 2000) -> RoadProfile:
    """Seeded random profile of an ISO 8608 class by harmonic superposition (one track per ``tracks_y``).

    r(x) = Σ sqrt(2 Gd(n_i) Δn) cos(2π n_i x + φ_i), Gd(n) = Gd(n0) (n/n0)^-2, φ_i uniform; tracks are
    independent (seeded by ``(seed, track)``). Spatial frequencies n in cycle/m. Profiles are immutable and
    cached by their arguments (a sweep reuses one seed's road at every speed).
    """
    return _iso8608_cached(str(road_class).upper(), float(x_start), float(x_end), int(seed),
                           tuple(float(y) for y in tracks_y), float(n_min), float(n_max), int(n_harmonics))


@lru_cache(maxsize=128)
def _iso8608_cached(road_class: str, x_start: float, x_end: float, seed: int, tracks_y: tuple[float, ...],
                    n_min: float, n_max: float, n_harmonics: int) -> RoadProfile:
    if road_class not in ISO8608_GD:
        raise FieldError("road.class", f"must be one of A–H, got {road_class!r}")
    if not x_end > x_start:
        raise FieldError("road", f"x_end must exceed x_start, got {x_start} to {x_end} m")
    if not 0 < n_min < n_max:
        raise FieldError("road.n_min", f"need 0 < n_min < n_max (cycle/m), got {n_min}, {n_max}")
    n, amp, phases = iso8608_harmonics(road_class, seed, len(tracks_y), n_min, n_max, n_harmonics)
    # Evaluate the harmonic sum on a uniform grid by one inverse FFT per track: with n_i = n_0 + iΔn and
    # dx = 1/(NΔn), Σ_i A_i cos(2π n_i x_j + φ_i) = Re[e^{2πi n_0 j dx} · N·ifft(A e^{i(φ + 2π n x_start)})_j mod N].
    dn = n[1] - n[0] if n.size > 1 else n_max - n_min
    n_fft = max(n.size, int(np.ceil(1.0 / (dn * min(0.05, 1.0 / (20.0 * n_max))))))
    dx = 1.0 / (n_fft * dn)
    j = np.arange(int(np.ceil((x_end - x_start) / dx)) + 1)
    x = x_start + j * dx
    carrier = np.exp(2j * np.pi * n[0] * j * dx)
    samples = []
    for phase in phases:
        coeff = amp * np.exp(1j * (phase + 2 * np.pi * n * x_start))
        periodic = np.fft.ifft(coeff, n_fft) * n_fft
        samples.append(np.real(carrier * periodic[j % n_fft]))
    return RoadProfile(np.asarray(tracks_y, float), _CubicTracks(x, tuple(samples)), (float(x[0]), float(x[-1])),
                       f"ISO 8608 class {road_class}, seed {seed}")


class _CubicTracks(Sequence):
    """The C² cubic splines through sampled tracks, built at first use: a process that never evaluates the
    road (the bridge node, which needs only the contact positions) never imports scipy.interpolate."""

    def __init__(self, x: np.ndarray, samples: tuple[np.ndarray, ...]) -> None:
        self._x, self._samples = x, samples
        self._splines: tuple[CubicSpline, ...] | None = None

    def _built(self) -> tuple[CubicSpline, ...]:
        if self._splines is None:
            from scipy.interpolate import CubicSpline
            self._splines = tuple(CubicSpline(self._x, r) for r in self._samples)
        return self._splines

    def __getitem__(self, index):
        return self._built()[index]

    def __len__(self) -> int:
        return len(self._samples)


def iso8608_harmonics(road_class: str, seed: int, n_tracks: int, n_min: float = 0.011, n_max: float = 2.83,
                      n_harmonics: int = 2000) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Spatial frequencies n (cycle/m), amplitudes sqrt(2 Gd(n) Δn) (m) and one phase set per track."""
    n_edges = np.linspace(n_min, n_max, n_harmonics + 1)
    n = 0.5 * (n_edges[1:] + n_edges[:-1])
    amp = np.sqrt(2.0 * ISO8608_GD[road_class] * (n / ISO8608_N0) ** -2 * np.diff(n_edges))
    phases = [np.random.default_rng([int(seed), j]).uniform(0, 2 * np.pi, n.size) for j in range(n_tracks)]
    return n, amp, phases


def interpolant(x: np.ndarray, r: np.ndarray, interpolation: str = 'linear') -> Interpolant:
    """Elevation r (m) through samples at increasing x (m): ``linear`` (piecewise linear, slope piecewise
    constant), ``pchip`` (monotone C¹ cubic) or ``cubic`` (C² not-a-knot spline)."""
    from scipy.interpolate import CubicSpline, PchipInterpolator, make_interp_spline
    if interpolation == 'linear':
        return make_interp_spline(x, r, k=1)
    if interpolation == 'pchip':
        return PchipInterpolator(x, r)
    if interpolation == 'cubic':
        return CubicSpline(x, r)
    raise FieldError('road.interpolation', f'must be one of {", ".join(INTERPOLATIONS)}, got {interpolation!r}')


def profile_from_samples(x: np.ndarray, elevations: np.ndarray, tracks_y: Sequence[float] = (0.0,),
                         label: str = 'samples', interpolation: str = 'linear') -> RoadProfile:
    """Profile from samples: ``elevations`` (n,) or (n, n_tracks), m, at increasing ``x`` (m), joined by
    ``interpolation`` (see :func:`interpolant`)."""
    x = np.asarray(x, float)
    r = np.asarray(elevations, float).reshape(x.size, -1)
    if r.shape[1] != len(tracks_y):
        raise FieldError('road.tracks_y', f'{len(tracks_y)} tracks given but the profile has {r.shape[1]} columns')
    if interpolation not in INTERPOLATIONS:
        interpolant(x, r[:, 0], interpolation)   # raises, naming the allowed values
    need = _MIN_SAMPLES[interpolation]
    if x.size < need or np.any(np.diff(x) <= 0):
        raise FieldError('road.file', f'x must be strictly increasing with at least {need} samples '
                                      f'({interpolation} interpolation; got {x.size})')
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(x))):
        raise FieldError('road.file', 'x and the elevations must be finite (NaN or inf found)')
    return RoadProfile(np.asarray(tracks_y, float), tuple(interpolant(x, r[:, j], interpolation)
                                                          for j in range(r.shape[1])),
                       (float(x[0]), float(x[-1])), label)


def profile_from_file(path: str | Path, tracks_y: Sequence[float] = (0.0,), interpolation: str = 'linear'
                      ) -> RoadProfile:
    """CSV with a header line: column 1 x (m), then one elevation column (m) per track."""
    data = np.loadtxt(checked_file(path, 'road.file', 'road'), delimiter=',', skiprows=1, ndmin=2)
    return profile_from_samples(data[:, 0], data[:, 1:], tracks_y, label=f'file {Path(path).name}',
                                interpolation=interpolation)
