"""Virtual sensing: Kalman filter and Rauch–Tung–Striebel smoother on the modal state of the bridge.

State ``x = [ξ (m_d), ξ̇ (m_d), θ (q)]``: the modal coordinates and velocities of the *dynamic* modes
(those resolved by the IMU sample rate) and ``q`` parameters: the load scales, the optional load
residuals and a constant bias per fused sensor (a slow random walk, ``NoiseSettings.bias_std`` 0: none;
a steady load has no acceleration, so a constant one is no modal response: the bias is observable and a
MEMS offset does not bias the deflection). The load is the twin's modal load (``p = DMX²·φᵀF`` from the
contact forces of the twin's vehicles on the identified crossing) written as ``p(t) = Σ_i θ_i p_i(t)``:
one load scale θ_i per vehicle (a random walk, so a vehicle heavier than modelled does not bias the
deflection), optionally plus a modal load residual per dynamic mode (a
random walk too). Between filter samples the transition is the PIM propagator ``T = exp(HΔt)``; the
input enters through the twin's own forced response over the step, ``u_k = v_i(t_{k+1}) − T v_i(t_k)``
(``v_i`` the modal state of the twin under vehicle i's contact forces alone), which is exact whatever the
load does within the step, so with θ = 1 and no measurement the filter *is* the open-loop twin.

Measurements: deck accelerations at the IMUs through the modal acceleration output equation
``a = Σ_r φ_r(x_s) (p_r − 2ζ_rω_r ξ̇_r − ω_r² ξ_r)`` (direct feedthrough of the load). They are fused one
sensor at a time (scalar updates, diagonal measurement noise), so a missing or rejected sample is
simply not fused (a predict-only step for that sensor) and each sensor gets its own normalised
innovation squared (NIS). Modes above the filter's dynamic band (``dynamic_band``·sample rate) cannot be
resolved by the IMUs: they are not part of the state nor of the measurement (an IMU's anti-alias filter
removes them); their deflection is the twin's, scaled by the estimated load scales (quasi-static modes).

Layers (as scipy): compiled step functions that work in caller-owned buffers (:func:`predict`,
:func:`update_scalar`, :func:`smooth_step`), the stateful :class:`ModalKalmanFilter` (sample by sample, as
the live node uses it) and the record drivers :func:`filter_record` / :func:`smooth_record`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy import signal, stats

from .kalman_settings import DEFAULT_DYNAMIC_BAND, NoiseSettings
from .pim import linear_load_step, modal_state_matrix

FEEDTHROUGH_BAND = 0.4       # the load's feedthrough is low-passed at 0.4·rate (as an IMU's anti-alias filter)
NIS_ALPHA = 0.05             # two-sided significance of the χ² consistency bounds


# ----------------------------------------------------------------------------- compiled step functions
@njit(cache=True)
def predict(F, Q, x, P, x_out, P_out, work):
    """x_out = F x, P_out = F P Fᵀ + Q (work: (n, n) scratch). Buffers must not alias x, P. The zeros of F
    are skipped: the modal transition is 2 × 2 per mode and the parameters are random walks (identity
    rows), so F is mostly zeros and the cost grows with its non-zeros, not with n³."""
    n = x.shape[0]
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += F[i, j] * x[j]
        x_out[i] = s
    for i in range(n):
        for j in range(n):
            work[i, j] = 0.0
        for k in range(n):
            f = F[i, k]
            if f != 0.0:
                for j in range(n):
                    work[i, j] += f * P[k, j]
    for j in range(n):
        for i in range(j + 1):
            s = Q[i, j]
            for k in range(n):
                f = F[j, k]
                if f != 0.0:
                    s += work[i, k] * f
            P_out[i, j] = s
            P_out[j, i] = s


@njit(cache=True)
def update_scalar(h, d, y, r, x, P, ph):
    """Fuse one scalar measurement ``y = h·x + d + noise(var r)`` into x, P in place (Joseph-stable
    symmetric form). ph: (n,) scratch. Returns (innovation ν, innovation variance S)."""
    n = x.shape[0]
    pred = d
    for i in range(n):
        pred += h[i] * x[i]
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += P[i, j] * h[j]
        ph[i] = s
    S = r
    for i in range(n):
        S += h[i] * ph[i]
    nu = y - pred
    for i in range(n):
        x[i] += ph[i] / S * nu
    for i in range(n):
        ki = ph[i] / S
        for j in range(i, n):
            v = P[i, j] - ki * ph[j]
            P[i, j] = v
            P[j, i] = v
    return nu, S


@njit(cache=True)
def rows_mean_var(H, x, P, offset, mean, var):
    """mean = H x + offset, var = diag(H P Hᵀ) for rows H (n_out, n)."""
    n_out, n = H.shape
    for r in range(n_out):
        s = offset[r]
        v = 0.0
        for i in range(n):
            h = H[r, i]
            if h != 0.0:
                s += h * x[i]
                t = 0.0
                for j in range(n):
                    t += P[i, j] * H[r, j]
                v += h * t
        mean[r] = s
        var[r] = v


@njit(cache=True)
def add_outer_products(Q, G, out):
    """out = Q, plus Σ_c g_c g_cᵀ on its leading (len g) block; G: (n_c, len g)."""
    n = Q.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = Q[i, j]
    nc, ng = G.shape
    for c in range(nc):
        for i in range(ng):
            gi = G[c, i]
            for j in range(ng):
                out[i, j] += gi * G[c, j]


@njit(cache=True)
def _cholesky_solve(A, B, L, X):
    """X = A⁻¹ B for symmetric positive definite A (n, n), B (n, p); L: (n, n) scratch."""
    n = A.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = np.sqrt(max(s, 1e-300))
            else:
                L[i, j] = s / L[j, j]
    for c in range(B.shape[1]):
        for i in range(n):
            s = B[i, c]
            for k in range(i):
                s -= L[i, k] * X[k, c]
            X[i, c] = s / L[i, i]
        for i in range(n - 1, -1, -1):
            s = X[i, c]
            for k in range(i + 1, n):
                s -= L[k, i] * X[k, c]
            X[i, c] = s / L[i, i]


@njit(cache=True)
def smooth_step(F, xf, Pf, xp1, Pp1, xs1, Ps1, xs, Ps, FP, L, Ct, D):
    """One RTS step backwards: (xs, Ps) at k from the filtered (xf, Pf) at k, the prediction (xp1, Pp1)
    and the smoothed (xs1, Ps1) at k+1. Scratch: FP, L, Ct, D (n, n)."""
    n = xf.shape[0]
    for i in range(n):            # FP = F Pf  (so Cᵀ = Pp1⁻¹ F Pf)
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += F[i, k] * Pf[k, j]
            FP[i, j] = s
    _cholesky_solve(Pp1, FP, L, Ct)
    for i in range(n):
        s = xf[i]
        for k in range(n):
            s += Ct[k, i] * (xs1[k] - xp1[k])
        xs[i] = s
    for i in range(n):            # D = (Ps1 − Pp1) Cᵀ
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += (Ps1[i, k] - Pp1[i, k]) * Ct[k, j]
            D[i, j] = s
    for i in range(n):
        for j in range(i, n):
            s = Pf[i, j]
            for k in range(n):
                s += Ct[k, i] * D[k, j]
            Ps[i, j] = s
            Ps[j, i] = s


# ----------------------------------------------------------------------------- model
@dataclass(frozen=True)
class LoadInput:
    """The twin's load on the filter grid, per unit of each vehicle's load scale.

    Grid step k is at filter time ``k·dt``; the arrays cover steps ``k0 .. k0 + n - 1`` and the load is
    zero elsewhere (before the vehicles enter, after the twin's crossing). v: (n, q_v, 2·m_d) the twin's
    [ξ, ξ̇] of the dynamic modes under each vehicle alone at step k; u: (n, q_v, 2·m_d) its forced
    increment over step k → k+1, ``v(k+1) − T v(k)``; p: (n, q_v, m_d) the modal load at step k (m/s²);
    w_static: (n, q_v, n_out) deflection of the quasi-static modes at the output points (m). The
    ``*_fixed`` arrays (same shapes without the vehicle axis) are the part of the load that is not scaled
    (the dynamic contact forces of the twin's vehicles, by default), added as a known input.
    contact_noise: (n, n_c, 2·m_d) the [ξ, ξ̇] response over step k → k+1 to each contact's unmodelled
    force (its std, held over the step): the process noise that follows the vehicle.
    g_static: (n, q_v, n_g) each fused strain gauge's / displacement sensor's reading not carried by the
    dynamic modes (the quasi-static modes and the static share of the modes left out, ``model.gauges``) per
    unit load scale; g_fixed: (n, n_g) the same of the unscaled load. Empty (n_g = 0) without gauges.
    """

    k0: int
    v: np.ndarray
    u: np.ndarray
    p: np.ndarray
    w_static: np.ndarray
    v_fixed: np.ndarray
    u_fixed: np.ndarray
    p_fixed: np.ndarray
    w_fixed: np.ndarray
    contact_noise: np.ndarray
    g_static: np.ndarray | None = None
    g_fixed: np.ndarray | None = None

    @property
    def n_vehicles(self) -> int:
        return int(self.u.shape[1])

    def index(self, k: int) -> int:
        """Row of step k in the arrays, or -1 outside them."""
        i = k - self.k0
        return i if 0 <= i < self.u.shape[0] else -1

    def twin_state(self, k: int, scales: np.ndarray, out: np.ndarray) -> None:
        """The twin's [ξ, ξ̇] of the dynamic modes at step k with the given load scales, into ``out``."""
        i = self.index(k)
        if i < 0:
            out[:] = 0.0
        else:
            np.matmul(scales, self.v[i], out=out)
            out += self.v_fixed[i]

    def process_noise(self, Q: np.ndarray, k: int, out: np.ndarray) -> None:
        """Process noise of step k → k+1: ``Q`` plus the contacts' unmodelled forces, into ``out``."""
        i = self.index(k)
        if i < 0:
            out[:] = Q
        else:
            add_outer_products(Q, self.contact_noise[i], out)

    def add_fixed_increment(self, k: int, state: np.ndarray) -> None:
        """Add the unscaled load's forced increment over step k → k+1 to [ξ, ξ̇] (in place)."""
        i = self.index(k)
        if i >= 0:
            state += self.u_fixed[i]

    def fixed_outputs(self, k: int, phi: np.ndarray, accel: np.ndarray, deflection: np.ndarray | None = None
                      ) -> None:
        """The unscaled load's feedthrough acceleration ``φ·p_fixed`` at shapes ``phi`` (and its
        quasi-static modes' deflection at the output points) at step k, into the buffers."""
        i = self.index(k)
        if i < 0:
            accel[:] = 0.0
            if deflection is not None:
                deflection[:] = 0.0
            return
        np.matmul(phi, self.p_fixed[i], out=accel)
        if deflection is not None:
            deflection[:] = self.w_fixed[i]

    def gauge_outputs(self, k: int, H: np.ndarray, offset: np.ndarray, m: int) -> None:
        """The gauges' load-scale columns of their rows ``H`` (n_g, n) and the unscaled load's share
        ``offset`` (n_g,) at step k (m: the dynamic modes; the load scales follow ξ, ξ̇)."""
        if self.g_static is None or not H.shape[0]:
            return
        i = self.index(k)
        nv = self.n_vehicles
        if i < 0:
            H[:, 2 * m:2 * m + nv] = 0.0
            offset[:] = 0.0
        else:
            H[:, 2 * m:2 * m + nv] = self.g_static[i].T
            offset[:] = self.g_fixed[i]


@dataclass(frozen=True, eq=False)
class ModalFilterModel:
    """The discrete state-space model of the filter: dense matrices of the dynamic modes, the sensor and
    output-point shapes, the noise. Build it with :meth:`build`."""

    dt: float                     # s, filter step (the IMU sample period)
    omega: np.ndarray             # (m_d,) rad/s of the dynamic modes
    zeta: np.ndarray              # (m_d,)
    dynamic: np.ndarray           # (m,) bool over the basis modes: in the state (else quasi-static)
    phi_sensors: np.ndarray       # (n_s, m_d) shapes of the dynamic modes at the sensors
    phi_points: np.ndarray        # (n_out, m_d) at the output points
    sensor_names: tuple[str, ...]
    point_names: tuple[str, ...]
    n_vehicles: int
    T: np.ndarray                 # (2m_d, 2m_d) PIM propagator over dt
    G_residual: np.ndarray        # (2m_d, m_d) response to a unit modal load held over the step (g0 + g1)
    Q: np.ndarray                 # (n, n) process noise
    P0: np.ndarray                # (n, n) prior covariance
    x0: np.ndarray                # (n,) prior mean
    residual: bool                # modal load residual states present
    n_bias: int = 0               # sensor bias states (0, or one per IMU), the last of the state
    gauge_rows: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))   # (n_g, m_d) fused gauges
    gauge_names: tuple[str, ...] = ()

    @property
    def m(self) -> int:
        """Number of dynamic modes."""
        return int(self.omega.size)

    @property
    def n(self) -> int:
        """State dimension 2·m_d + q."""
        return int(self.Q.shape[0])

    @property
    def q(self) -> int:
        """Parameters: the load scales, then the residuals, then the sensor biases."""
        return self.n - 2 * self.m

    @property
    def bias_index(self) -> int:
        """State index of the first sensor's bias (the biases are the last ``n_bias`` states)."""
        return self.n - self.n_bias

    @classmethod
    def build(cls, basis, dt: float, sensors: dict[str, tuple[float, float]],
              points: dict[str, tuple[float, float]], peak_load: np.ndarray, n_vehicles: int = 1,
              noise: NoiseSettings | None = None, scale_prior: Sequence[float] | None = None,
              dynamic_band: float = DEFAULT_DYNAMIC_BAND, gauges: dict[str, np.ndarray] | None = None
              ) -> ModalFilterModel:
        """Model of a ModalBasis sampled every ``dt`` s; ``peak_load`` (m,) the twin's peak |p| per mode
        (m/s², sets the relative load noise); ``scale_prior`` the prior mean of each load scale; ``gauges``
        the fused strain gauges / displacement sensors: name → their reading per unit modal coordinate of
        every mode of the basis (``DeckGauges.rows``), measured after the IMUs."""
        from vbi_twin.errors import FieldError
        noise = noise or NoiseSettings()
        noise.validate()
        if not (np.isfinite(dt) and dt > 0):
            raise FieldError('dt', f'must be a positive filter step in s, got {dt}')
        if not 0 < dynamic_band <= 0.5:
            raise FieldError('dynamic_band', f'must be in (0, 0.5] (fraction of the sample rate), got {dynamic_band}')
        dynamic = np.asarray(basis.frequencies_hz) < dynamic_band / dt
        if not dynamic.any():
            raise FieldError('rate', f'{1 / dt:g} Hz resolves no mode (lowest {basis.frequencies_hz[0]:.3g} Hz needs '
                                     f'a rate above {basis.frequencies_hz[0] / dynamic_band:.3g} Hz)')
        omega = np.asarray(basis.omega, float)[dynamic]
        zeta = np.broadcast_to(np.asarray(basis.zeta, float), basis.omega.shape)[dynamic]
        m = omega.size

        def shapes(where: dict[str, tuple[float, float]]) -> np.ndarray:
            if not where:
                return np.zeros((0, m))
            xy = np.array(list(where.values()), float).reshape(-1, 2)
            return np.ascontiguousarray(basis.shapes.values(xy[:, 0], xy[:, 1])[:, dynamic])

        Tm, G0, G1 = linear_load_step(modal_state_matrix(omega, zeta), dt)       # (m, 2, 2) each
        T = np.zeros((2 * m, 2 * m))
        idx = np.arange(m)
        for a in range(2):
            for b in range(2):
                T[a * m + idx, b * m + idx] = Tm[:, a, b]
        g = (G0 + G1)[:, :, 1]                                                   # (m, 2) unit load held
        G_res = np.zeros((2 * m, m))
        G_res[idx, idx] = g[:, 0]
        G_res[m + idx, idx] = g[:, 1]
        residual = noise.residual_walk > 0
        n_bias = len(sensors) if noise.bias_std > 0 else 0
        q = n_vehicles + (m if residual else 0) + n_bias
        n = 2 * m + q
        b0 = n - n_bias
        sigma = noise.load_noise_rel * np.asarray(peak_load, float)[dynamic] + noise.load_noise_abs
        Q = np.zeros((n, n))
        Q[:2 * m, :2 * m] = (G_res * sigma**2) @ G_res.T
        Q[2 * m:2 * m + n_vehicles, 2 * m:2 * m + n_vehicles] = np.eye(n_vehicles) * noise.scale_walk**2 * dt
        if residual:
            Q[2 * m + n_vehicles:b0, 2 * m + n_vehicles:b0] = np.eye(m) * noise.residual_walk**2 * dt
        Q[b0:, b0:] = np.eye(n_bias) * noise.bias_walk**2 * dt
        P0 = np.zeros((n, n))
        a0 = noise.initial_accel_std
        P0[idx, idx] = (a0 / omega**2)**2
        P0[m + idx, m + idx] = (a0 / omega)**2
        P0[2 * m:2 * m + n_vehicles, 2 * m:2 * m + n_vehicles] = np.eye(n_vehicles) * noise.scale_std**2
        if residual:
            residual_prior = noise.scale_std * np.asarray(peak_load, float)[dynamic]
            P0[2 * m + n_vehicles:b0, 2 * m + n_vehicles:b0] = np.diag(residual_prior**2 + noise.residual_walk**2 * dt)
        P0[b0:, b0:] = np.eye(n_bias) * noise.bias_std**2
        x0 = np.zeros(n)
        x0[2 * m:2 * m + n_vehicles] = 1.0 if scale_prior is None else np.asarray(scale_prior, float)
        gauges = gauges or {}
        gauge_rows = (np.ascontiguousarray(np.array(list(gauges.values()), float).reshape(-1, dynamic.size)[:, dynamic])
                      if gauges else np.zeros((0, m)))
        return cls(float(dt), omega, zeta, dynamic, shapes(sensors), shapes(points), tuple(sensors), tuple(points),
                   int(n_vehicles), T, G_res, Q, P0, x0, residual, n_bias, gauge_rows, tuple(gauges))

    def fill_transition(self, load: LoadInput, k: int, F: np.ndarray) -> None:
        """Write the transition matrix of step k → k+1 into F (only the input columns change)."""
        m, nv = self.m, self.n_vehicles
        i = load.index(k)
        cols = F[:2 * m, 2 * m:2 * m + nv]
        if i < 0:
            cols[:] = 0.0
        else:
            cols[:] = load.u[i].T

    def acceleration_rows(self, phi: np.ndarray) -> np.ndarray:
        """Deck acceleration rows ``a = H x`` (n_pts, n) for shapes ``phi`` (n_pts, m_d), with zero load
        columns (:meth:`set_load_rows` fills them per step) and no sensor bias."""
        m = self.m
        H = np.zeros((phi.shape[0], self.n))
        H[:, :m] = -phi * self.omega**2
        H[:, m:2 * m] = -phi * (2 * self.zeta * self.omega)
        if self.residual:
            H[:, 2 * m + self.n_vehicles:self.bias_index] = phi
        return H

    @property
    def n_measured(self) -> int:
        """Fused measurements per step: the IMUs, then the gauges."""
        return len(self.sensor_names) + len(self.gauge_names)

    def sensor_rows(self) -> np.ndarray:
        """Measurement rows (n_s + n_g, n): each IMU's deck acceleration plus its own bias state, then each
        gauge's reading of the dynamic modes (its load columns: :meth:`LoadInput.gauge_outputs`)."""
        ns = len(self.sensor_names)
        H = np.zeros((self.n_measured, self.n))
        H[:ns] = self.acceleration_rows(self.phi_sensors)
        if self.n_bias:
            H[:ns, self.bias_index:] = np.eye(self.n_bias)
        H[ns:, :self.m] = self.gauge_rows
        return H

    def set_load_rows(self, load: LoadInput, k: int, phi: np.ndarray, H: np.ndarray) -> None:
        """The load-scale columns of acceleration rows at step k: the feedthrough ``φ·p_i(t_k)``."""
        m, nv = self.m, self.n_vehicles
        i = load.index(k)
        if i < 0:
            H[:, 2 * m:2 * m + nv] = 0.0
        else:
            np.matmul(phi, load.p[i].T, out=H[:, 2 * m:2 * m + nv])

    def deflection_rows(self) -> np.ndarray:
        """Deflection output rows ``w = H x`` (n_out, n) at the points (load columns: see
        :meth:`set_deflection_load_rows`)."""
        H = np.zeros((len(self.point_names), self.n))
        H[:, :self.m] = self.phi_points
        return H

    def set_deflection_load_rows(self, load: LoadInput, k: int, H: np.ndarray) -> None:
        """The quasi-static modes' deflection per unit load scale at step k."""
        m, nv = self.m, self.n_vehicles
        i = load.index(k)
        if i < 0:
            H[:, 2 * m:2 * m + nv] = 0.0
        else:
            H[:, 2 * m:2 * m + nv] = load.w_static[i].T


def vehicle_modal_loads(result, contacts_per_vehicle: Sequence[int], forces: np.ndarray | None = None
                        ) -> np.ndarray:
    """Modal load ``p = DMX²·φᵀF`` (nt, n_vehicles, m) of each vehicle's compressive contact loads in a
    simulated crossing (``forces`` (nt, nc) N, default the result's contact forces), m/s²."""
    basis = result.bridge
    nt, nc = result.contact_x.shape
    forces = result.contact_force if forces is None else np.broadcast_to(forces, (nt, nc))
    phi = basis.shapes.values(result.contact_x.ravel(), np.broadcast_to(result.contact_y, (nt, nc)).ravel())
    per_contact = -phi.reshape(nt, nc, -1) * forces[:, :, None] * basis.dmx**2
    bounds = np.concatenate([[0], np.cumsum(contacts_per_vehicle)])
    return np.stack([per_contact[:, lo:hi].sum(axis=1) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)],
                    axis=1)


def twin_load_input(model: ModalFilterModel, result, contacts_per_vehicle: Sequence[int], substeps: int,
                    k0: int, phi_points_all: np.ndarray, static_loads: np.ndarray,
                    contact_noise_rel: float = 0.0, gauges=None) -> LoadInput:
    """LoadInput from a simulated crossing whose step is ``model.dt / substeps`` and whose t = 0 is filter
    step ``k0``: modal responses by PIM over the twin's steps (exact for its piecewise-linear load),
    sampled every ``substeps`` twin steps.

    The load scale θ_i of vehicle i multiplies the modal load of its static axle loads ``static_loads``
    (nc,) N moving along its path (its weight) and everything that load does to the deck; the rest of the
    contact forces (the dynamic interaction) is a known input. With θ = 1 the input reproduces the twin
    exactly. The load's feedthrough into the accelerations is low-passed at FEEDTHROUGH_BAND · rate, as an
    IMU's anti-alias filter would (the wheel forces carry the road's roughness far above the IMU band).
    Each contact's unmodelled force has the std ``contact_noise_rel``·static load (N).
    ``phi_points_all`` (n_out, m): every basis mode at the output points. ``gauges`` (a
    ``model.gauges.DeckGauges`` of the fused gauges, on the result's basis, in the order of
    ``model.gauge_names``): their quasi-static share per load scale (``LoadInput.g_static``)."""
    from .steppers import modal_response
    basis = result.bridge
    if abs(result.dt * substeps - model.dt) > 1e-9 * model.dt:
        raise ValueError(f'twin step {result.dt} s × {substeps} is not the filter step {model.dt} s')
    total = vehicle_modal_loads(result, contacts_per_vehicle)                          # (nt, nv, m)
    scaled = vehicle_modal_loads(result, contacts_per_vehicle, static_loads)
    fixed = (total - scaled).sum(axis=1)                                               # (nt, m)
    nt, nv, m_all = total.shape
    coarse = np.arange((nt - 1) // substeps + 1) * substeps
    dyn = model.dynamic
    cutoff = FEEDTHROUGH_BAND / model.dt
    sos = signal.butter(8, cutoff, btype='lowpass', fs=1.0 / result.dt, output='sos') \
        if cutoff < 0.45 / result.dt else None

    n_g = 0 if gauges is None else gauges.n
    bounds = np.concatenate([[0], np.cumsum(contacts_per_vehicle)]).astype(int)
    x_coarse = result.contact_x[coarse]
    static_f = np.broadcast_to(np.asarray(static_loads, float), result.contact_x.shape)[coarse]
    loads_f = result.contact_force[coarse]

    def sampled(p_fine: np.ndarray, forces: np.ndarray) -> tuple[np.ndarray, ...]:
        xi, xid, _ = modal_response(basis, result.dt, p_fine)
        state = np.concatenate([xi[coarse][:, dyn], xid[coarse][:, dyn]], axis=1)              # (n, 2m_d)
        increment = np.zeros_like(state)
        increment[:-1] = state[1:] - state[:-1] @ model.T.T
        p_band = p_fine if sos is None or nt < 64 else signal.sosfiltfilt(sos, p_fine, axis=0)
        g = np.zeros((coarse.size, n_g))
        if n_g:        # quasi-static modes + the static share of the modes left out, under ``forces``
            xi_qs = np.zeros((coarse.size, m_all))
            xi_qs[:, ~dyn] = xi[coarse][:, ~dyn]
            g = gauges.values(xi_qs, x_coarse, result.contact_y, forces)
        return (state, increment, p_band[coarse][:, dyn], xi[coarse][:, ~dyn] @ phi_points_all[:, ~dyn].T, g)

    def own(forces: np.ndarray, i: int) -> np.ndarray:
        out = np.zeros_like(forces)
        out[:, bounds[i]:bounds[i + 1]] = forces[:, bounds[i]:bounds[i + 1]]
        return out

    parts = [sampled(scaled[:, i], own(static_f, i)) for i in range(nv)]
    v, u, p, w_static, g_static = (np.stack([part[j] for part in parts], axis=1) for j in range(5))
    v_f, u_f, p_f, w_f, g_f = sampled(fixed, loads_f - static_f)
    # unit modal load of each contact at the filter steps, times its force std, through the held-load step
    n = coarse.size
    x_c, y_c = result.contact_x[coarse], np.broadcast_to(result.contact_y, (n, result.contact_x.shape[1]))
    phi_c = basis.shapes.values(x_c.ravel(), y_c.ravel())[:, dyn].reshape(n, -1, model.m)
    unit = phi_c * (basis.dmx[dyn]**2) * (contact_noise_rel * np.asarray(static_loads, float))[None, :, None]
    noise = unit @ model.G_residual.T                                                   # (n, nc, 2m_d)
    return LoadInput(int(k0), v, u, p, w_static, v_f, u_f, p_f, w_f, np.ascontiguousarray(noise),
                     np.ascontiguousarray(g_static), np.ascontiguousarray(g_f))


def initial_transition(model: ModalFilterModel) -> np.ndarray:
    """Transition matrix with zero input columns: [[T, G], [0, I]]."""
    n, m = model.n, model.m
    F = np.eye(n)
    F[:2 * m, :2 * m] = model.T
    if model.residual:
        F[:2 * m, 2 * m + model.n_vehicles:model.bias_index] = model.G_residual
    return F


# ----------------------------------------------------------------------------- consistency
def nis_bounds(n_samples: int, dof: int = 1, alpha: float = NIS_ALPHA) -> tuple[float, float]:
    """Two-sided χ² bounds of the mean NIS (or NEES) over ``n_samples`` independent samples of ``dof``
    degrees of freedom: the mean lies inside with probability 1 − alpha when the filter is consistent."""
    if n_samples <= 0:
        return float('nan'), float('nan')
    k = n_samples * dof
    return float(stats.chi2.ppf(alpha / 2, k) / n_samples), float(stats.chi2.ppf(1 - alpha / 2, k) / n_samples)


@dataclass
class InnovationStats:
    """Running NIS of one sensor: count, sum and the χ² verdict (``consistent``)."""

    fused: int = 0
    nis_sum: float = 0.0
    missing: int = 0

    @property
    def nis_mean(self) -> float:
        return self.nis_sum / self.fused if self.fused else float('nan')

    def bounds(self) -> tuple[float, float]:
        return nis_bounds(self.fused)

    @property
    def consistent(self) -> bool | None:
        """True inside the 95 % χ² bounds, False outside, None with no samples."""
        if not self.fused:
            return None
        lo, hi = self.bounds()
        return bool(lo <= self.nis_mean <= hi)

    @property
    def verdict(self) -> str:
        """'consistent' (inside the bounds), 'mismatch' (above: the innovations are larger than the model
        allows, model and bridge disagree), 'conservative' (below: more process noise than the data need),
        or 'no data'."""
        if not self.fused:
            return 'no data'
        lo, hi = self.bounds()
        return 'mismatch' if self.nis_mean > hi else 'conservative' if self.nis_mean < lo else 'consistent'

    def to_json(self) -> dict[str, object]:
        lo, hi = self.bounds()
        return {'nis_mean': self.nis_mean if self.fused else None, 'nis_bounds': [lo, hi] if self.fused else None,
                'consistent': self.consistent, 'verdict': self.verdict, 'fused': self.fused, 'missing': self.missing}


# ----------------------------------------------------------------------------- the stateful filter
class ModalKalmanFilter:
    """Sample-by-sample filter: ``step(z)`` advances one filter step and fuses the sensors' values.

    ``z`` (n_s + n_g,) holds the gravity-free deck acceleration of each IMU at the new step (m/s², up),
    then each gauge's reading (strain m/m, displacement m); NaN = no sample (not fused: a predict-only
    step for that sensor). ``r`` the measurement noise variances (m²/s⁴, then m²/m² or m²). Every buffer
    is allocated here; ``step`` allocates nothing. After a step, ``x_pred``/``P_pred`` hold its prediction
    and ``x``/``P`` the filtered state.
    """

    def __init__(self, model: ModalFilterModel, load: LoadInput, r: np.ndarray, k_start: int = 0) -> None:
        self.model, self.load = model, load
        self.r = np.asarray(r, float).copy()
        if self.r.shape != (model.n_measured,) or np.any(~np.isfinite(self.r)) or np.any(self.r <= 0):
            from vbi_twin.errors import FieldError
            raise FieldError('noise', f'measurement variances must be finite and > 0, one per sensor, got {r}')
        n, ns = model.n, model.n_measured
        self._n_imu = len(model.sensor_names)
        self.F = initial_transition(model)
        self.x, self.P = model.x0.copy(), model.P0.copy()
        # a record that starts with a vehicle on the deck: the prior is the twin's state, scaled
        load.twin_state(k_start, model.x0[2 * model.m:2 * model.m + model.n_vehicles], self.x[:2 * model.m])
        self._d = np.zeros(ns)
        self._Q = model.Q.copy()
        self._w_fixed, self._a_fixed = np.zeros(len(model.point_names)), np.zeros(len(model.point_names))
        self.x_pred, self.P_pred = model.x0.copy(), model.P0.copy()
        self._work, self._ph = np.zeros((n, n)), np.zeros(n)
        self.H_s = model.sensor_rows()
        self.H_a = model.acceleration_rows(model.phi_points)
        self.H_w = model.deflection_rows()
        self.innovation = np.full(ns, np.nan)
        self.innovation_var = np.full(ns, np.nan)
        self.stats = [InnovationStats() for _ in range(ns)]
        self.k = k_start - 1          # the first step() is step k_start, fused on the prior
        self._first = True

    def step(self, z: np.ndarray) -> None:
        """Advance to step k + 1 (the first call: to ``k_start``, on the prior) and fuse ``z``."""
        model = self.model
        if not self._first:
            model.fill_transition(self.load, self.k, self.F)
            self.load.process_noise(model.Q, self.k, self._Q)
            predict(self.F, self._Q, self.x, self.P, self.x_pred, self.P_pred, self._work)
            self.load.add_fixed_increment(self.k, self.x_pred[:2 * model.m])
            self.x[:] = self.x_pred
            self.P[:] = self.P_pred
        self.k += 1
        self._first = False
        ni = self._n_imu
        model.set_load_rows(self.load, self.k, model.phi_sensors, self.H_s[:ni])
        self.load.fixed_outputs(self.k, model.phi_sensors, self._d[:ni])
        self.load.gauge_outputs(self.k, self.H_s[ni:], self._d[ni:], model.m)
        for s in range(self.H_s.shape[0]):
            value = z[s]
            if not np.isfinite(value):
                self.innovation[s] = np.nan
                self.innovation_var[s] = np.nan
                self.stats[s].missing += 1
                continue
            nu, S = update_scalar(self.H_s[s], self._d[s], value, self.r[s], self.x, self.P, self._ph)
            self.innovation[s] = nu
            self.innovation_var[s] = S
            st = self.stats[s]
            st.fused += 1
            st.nis_sum += nu * nu / S

    def start_event(self, load: LoadInput) -> None:
        """A new vehicle event from the next step on: its load input replaces the current one and the load
        scales restart from their prior (a new vehicle's weight owes nothing to the last one's); the deck's
        modal state and the sensor biases carry on. One event's vehicles at a time: an earlier event's load
        still on the deck is dropped (the live twin runs its events one after another)."""
        m, nv = self.model.m, self.model.n_vehicles
        s = slice(2 * m, 2 * m + nv)
        self.load = load
        self.x[s] = self.model.x0[s]
        self.P[s, :] = 0.0
        self.P[:, s] = 0.0
        self.P[s, s] = self.model.P0[s, s]

    def outputs(self, w: np.ndarray, w_var: np.ndarray, a: np.ndarray, a_var: np.ndarray) -> None:
        """Deflection (m, up) and acceleration (m/s², up) at the output points now, with variances."""
        point_outputs(self.model, self.load, self.k, self.x, self.P, self.H_w, self.H_a, w, w_var, a, a_var,
                      self._w_fixed, self._a_fixed)

    @property
    def load_scale(self) -> np.ndarray:
        """Current load scale per vehicle (1 = the twin's vehicle)."""
        m = self.model
        return self.x[2 * m.m:2 * m.m + m.n_vehicles]

    def bias(self, value: np.ndarray, var: np.ndarray) -> None:
        """Current bias estimate per sensor (m/s², what it reads above its deck acceleration + g) and its
        variance, into the (n_s,) buffers; 0 and 0 without bias states."""
        b = self.model.bias_index
        if self.model.n_bias:
            value[:] = self.x[b:]
            np.copyto(var, np.diagonal(self.P)[b:])
        else:
            value[:] = 0.0
            var[:] = 0.0


def point_outputs(model: ModalFilterModel, load: LoadInput, k: int, x: np.ndarray, P: np.ndarray,
                  H_w: np.ndarray, H_a: np.ndarray, w: np.ndarray, w_var: np.ndarray, a: np.ndarray,
                  a_var: np.ndarray, w_fixed: np.ndarray, a_fixed: np.ndarray) -> None:
    """Deflection and acceleration at the model's points for state (x, P) at step k, into w.., a..
    (H_w, H_a: the model's deflection / acceleration rows at the points, load columns updated here;
    w_fixed, a_fixed: (n_out,) scratch for the unscaled load's share)."""
    model.set_deflection_load_rows(load, k, H_w)
    model.set_load_rows(load, k, model.phi_points, H_a)
    load.fixed_outputs(k, model.phi_points, a_fixed, w_fixed)
    rows_mean_var(H_w, x, P, w_fixed, w, w_var)
    rows_mean_var(H_a, x, P, a_fixed, a, a_var)


# ----------------------------------------------------------------------------- record drivers
@dataclass
class FilterRecord:
    """Filtered (and, after :func:`smooth_record`, smoothed) history of a record of N filter steps."""

    k0: int
    x_filt: np.ndarray            # (N, n)
    P_filt: np.ndarray            # (N, n, n)
    x_pred: np.ndarray            # (N, n) prediction of step k from k-1 (row 0: the prior)
    P_pred: np.ndarray
    innovation: np.ndarray        # (N, n_s) NaN where not fused
    innovation_var: np.ndarray
    stats: list[InnovationStats]
    x_smooth: np.ndarray | None = None
    P_smooth: np.ndarray | None = None
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return int(self.x_filt.shape[0])


def filter_record(model: ModalFilterModel, load: LoadInput, z: np.ndarray, r: np.ndarray,
                  k0: int = 0, events: dict[int, LoadInput] | None = None) -> FilterRecord:
    """Run the filter over measurements z (N, n_s) at steps k0 .. k0+N-1 (NaN = missing); ``events``: step →
    the load input of a vehicle event starting there (:meth:`ModalKalmanFilter.start_event`), as the live
    node applies them."""
    z = np.asarray(z, float)
    N, n = z.shape[0], model.n
    kf = ModalKalmanFilter(model, load, r, k_start=k0)
    rec = FilterRecord(k0, np.zeros((N, n)), np.zeros((N, n, n)), np.zeros((N, n)), np.zeros((N, n, n)),
                       np.full(z.shape, np.nan), np.full(z.shape, np.nan), kf.stats)
    events = events or {}
    for i in range(N):
        if i and k0 + i in events:
            kf.start_event(events[k0 + i])
        kf.step(z[i])
        rec.x_pred[i], rec.P_pred[i] = kf.x_pred, kf.P_pred
        rec.x_filt[i], rec.P_filt[i] = kf.x, kf.P
        rec.innovation[i], rec.innovation_var[i] = kf.innovation, kf.innovation_var
    return rec


def smooth_record(model: ModalFilterModel, load: LoadInput, rec: FilterRecord) -> FilterRecord:
    """Rauch–Tung–Striebel smoother over a filtered record (in place: sets x_smooth, P_smooth)."""
    N, n = rec.n_steps, model.n
    xs, Ps = np.empty_like(rec.x_filt), np.empty_like(rec.P_filt)
    xs[-1], Ps[-1] = rec.x_filt[-1], rec.P_filt[-1]
    F = initial_transition(model)
    FP, L, Ct, D = (np.zeros((n, n)) for _ in range(4))
    for i in range(N - 2, -1, -1):
        model.fill_transition(load, rec.k0 + i, F)
        smooth_step(F, rec.x_filt[i], rec.P_filt[i], rec.x_pred[i + 1], rec.P_pred[i + 1], xs[i + 1], Ps[i + 1],
                    xs[i], Ps[i], FP, L, Ct, D)
    rec.x_smooth, rec.P_smooth = xs, Ps
    return rec


def record_outputs(model: ModalFilterModel, load: LoadInput, rec: FilterRecord, smoothed: bool = True,
                   events: dict[int, LoadInput] | None = None) -> dict[str, np.ndarray]:
    """Point deflection / acceleration histories with variances: ``w, w_var, a, a_var`` (N, n_out) (``events``
    as for :func:`filter_record`)."""
    x, P = (rec.x_smooth, rec.P_smooth) if smoothed and rec.x_smooth is not None else (rec.x_filt, rec.P_filt)
    N, npts = rec.n_steps, len(model.point_names)
    out = {key: np.zeros((N, npts)) for key in ('w', 'w_var', 'a', 'a_var')}
    H_w, H_a = model.deflection_rows(), model.acceleration_rows(model.phi_points)
    w_fixed, a_fixed = np.zeros(npts), np.zeros(npts)
    events = events or {}
    for i in range(N):
        if i and rec.k0 + i in events:
            load = events[rec.k0 + i]
        point_outputs(model, load, rec.k0 + i, x[i], P[i], H_w, H_a, out['w'][i], out['w_var'][i], out['a'][i],
                      out['a_var'][i], w_fixed, a_fixed)
    return out


def record_bias(model: ModalFilterModel, rec: FilterRecord, smoothed: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Each sensor's bias estimate (N, n_s), m/s², and its 1-σ (zeros without bias states)."""
    x, P = (rec.x_smooth, rec.P_smooth) if smoothed and rec.x_smooth is not None else (rec.x_filt, rec.P_filt)
    b, ns = model.bias_index, model.n_bias
    if not ns:
        zero = np.zeros((rec.n_steps, len(model.sensor_names)))
        return zero, zero.copy()
    return x[:, b:].copy(), np.sqrt(np.diagonal(P, axis1=1, axis2=2)[:, b:])


def bias_summary(bias: np.ndarray, sd: np.ndarray) -> dict[str, float]:
    """One sensor's bias history as reported: median, its median 1-σ, the range (drift), m/s²."""
    return {'bias_m_s2': float(np.median(bias)), 'sigma_m_s2': float(np.median(sd)),
            'min_m_s2': float(np.min(bias)), 'max_m_s2': float(np.max(bias))}


def open_loop_outputs(model: ModalFilterModel, load: LoadInput, n_steps: int, k0: int = 0) -> dict[str, np.ndarray]:
    """The open-loop twin (no measurement, load scales at their prior) at the points: ``w``, ``a`` (N, n_out)."""
    rec = filter_record(model, load, np.full((n_steps, model.n_measured), np.nan), np.ones(model.n_measured), k0)
    out = record_outputs(model, load, rec, smoothed=False)
    return {'w': out['w'], 'a': out['a']}
