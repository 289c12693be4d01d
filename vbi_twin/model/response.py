"""Responses derived from a crossing: quasi-static response, peaks, DAF, MPS/MPN, DAC.

Definitions (the paper as read in docs/paper.md, with the project choices documented there):
- DAF (Eq. 12) at a point: ``max_t |w_dyn| / max_t |w_sta|``, the quasi-static response being the
  deck under the vehicles' static axle loads moved along the same paths. ``w_dyn`` is the modal
  solution plus the static contribution of the omitted modes (mode-acceleration correction), so the
  ratio compares responses of the same structural model however few modes are retained.
- MPS/MPN (Eq. 7, 8): ``z_r^i(k) = φ_r(i) ξ_r(k)``, ``RMS_r^i = sqrt(mean_k z²)``;
  MPS_r = Σ_i RMS_r^i / Σ_r Σ_i RMS_r^i; MPN over a node set is the same ratio on that set, and the
  per-node field ``MPN_r^i = RMS_r^i / Σ_{i∈set} Σ_r RMS_r^i`` (Eq. 8 numerator per node).
- DA (Eq. 13): ``DA_i = Σ_v Σ_r MPN_r^i / (M_r |ω_r² − ω_v²|_ζ)`` with the damped receptance modulus
  ``|ω_r² − ω_v²|_ζ = sqrt((ω_r² − ω_v²)² + (2 ζ_r ω_r ω_v)²)`` (equal to Eq. 13 when ζ = 0, finite at
  resonance); DAC_i = DA_i / DA_ref (Eq. 14, reference = the DAF point).
- Corrected DAF (project choice): ``DAF*_i = 1 + (DAF_i − 1) · DAC_i``: the dynamic increment weighted by
  the node's relative dynamic amplitude, so spuriously large ratios near supports (tiny static
  deflection) are damped down while the reference point keeps its DAF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import FieldError
from .jit import kernel
from .results import SimulationResult
from .traffic import Traffic


# ----------------------------------------------------------------------------- quasi-static
@dataclass(frozen=True, eq=False)
class ModalStaticFlexibility:
    """Static flexibility from modes: ``Σ_r φ_r(load) φ_r(out) DMX_r² / ω_r²`` (m/N, upward)."""

    basis: object
    x_out: np.ndarray
    y_out: np.ndarray

    def at(self, x_load: np.ndarray, y_load: np.ndarray | float = 0.0) -> np.ndarray:
        """(n_load, n_out) static displacement at the outputs per unit upward force at each load."""
        if np.any(self.basis.omega <= 0):
            raise ValueError("modal static flexibility needs all ω > 0 (no rigid-body modes)")
        w = self.basis.dmx**2 / self.basis.omega**2
        phi_out = self.basis.shapes.values(self.x_out, self.y_out)
        phi_load = self.basis.shapes.values(np.atleast_1d(x_load), y_load)
        return (phi_load * w) @ phi_out.T


BLOCK_BYTES = 32 * 2**20  # scratch per block of time steps in the responses below (results do not depend on it)


def time_blocks(nt: int, bytes_per_step: int) -> list[slice]:
    """Consecutive blocks of the nt steps whose scratch (bytes_per_step each) fits BLOCK_BYTES."""
    size = max(1, BLOCK_BYTES // max(1, bytes_per_step))
    return [slice(lo, min(nt, lo + size)) for lo in range(0, nt, size)]


def _loads_response(at, n_out: int, x: np.ndarray, y: np.ndarray, loads: np.ndarray) -> np.ndarray:
    """Σ_j at(x_tj, y_j) · loads_tj over the contacts j: (nt, n_out) (x, loads: (nt, nc); ``at`` a
    flexibility's ``at``), block by block in time so the (nt·nc, n_out) flexibility never exists whole."""
    nt, nc = x.shape
    out = np.empty((nt, n_out))
    for b in time_blocks(nt, 4 * nc * n_out * 8):
        n = b.stop - b.start
        G = at(x[b].ravel(), np.broadcast_to(y, (n, nc)).ravel())   # (n·nc, n_out)
        out[b] = np.einsum("tjo,tj->to", G.reshape(n, nc, n_out), loads[b])
    return out


def quasi_static_response(flexibility, traffic: Traffic, t: np.ndarray) -> np.ndarray:
    """Deck displacement (m, up) at the flexibility's output points under the static axle loads
    moving along the traffic's paths, at times ``t``: (nt, n_out)."""
    x, y, _ = traffic.contact_kinematics(np.asarray(t, float))
    P0 = traffic.combined.static_load
    return -_loads_response(flexibility.at, np.size(flexibility.x_out), x, y, np.broadcast_to(P0, x.shape))


# ----------------------------------------------------------------------------- peaks and DAF
@kernel
def _hermite_peaks(t, w, wd, out):
    """out[c] = max over time of |p_c(t)|, p the cubic Hermite interpolant of (w, w') per column
    (compiled; interpreted, a run uses the array form below)."""
    nt, nc = w.shape
    for c in range(nc):
        best = 0.0
        for k in range(nt):
            best = max(best, abs(w[k, c]))
        for k in range(nt - 1):
            h = t[k + 1] - t[k]
            w0, w1 = w[k, c], w[k + 1, c]
            m0, m1 = wd[k, c] * h, wd[k + 1, c] * h
            # |p| <= max(|w0|, |w1|) + 4/27 (|m0| + |m1|): skip intervals that cannot beat the best
            if max(abs(w0), abs(w1)) + (abs(m0) + abs(m1)) * (4.0 / 27.0) <= best:
                continue
            a = 6 * w0 + 3 * m0 - 6 * w1 + 3 * m1   # p'(s) = a s² + b s + c0
            b = -6 * w0 - 4 * m0 + 6 * w1 - 2 * m1
            c0 = m0
            roots = np.empty(2)
            n_roots = 0
            if abs(a) > 1e-300:
                disc = b * b - 4 * a * c0
                if disc >= 0:
                    sq = np.sqrt(disc)
                    roots[0] = (-b + sq) / (2 * a)
                    roots[1] = (-b - sq) / (2 * a)
                    n_roots = 2
            elif abs(b) > 1e-300:
                roots[0] = -c0 / b
                n_roots = 1
            for i in range(n_roots):
                s = roots[i]
                if 0.0 < s < 1.0:
                    p = ((2 * s**3 - 3 * s**2 + 1) * w0 + (s**3 - 2 * s**2 + s) * m0
                         + (-2 * s**3 + 3 * s**2) * w1 + (s**3 - s**2) * m1)
                    best = max(best, abs(p))
        out[c] = best


@_hermite_peaks.interpreted
def _hermite_peaks_arrays(t, w, wd, out):
    """:func:`_hermite_peaks` in numpy array operations, for interpreted runs: the samples' max, then the
    interior extrema of only the intervals whose bound exceeds it (the loop's result, bit for bit)."""
    nt, nc = w.shape
    best = np.abs(w).max(axis=0) if nt else np.zeros(nc)
    if nt > 1:
        h = np.diff(t)[:, None]
        w0, w1 = w[:-1], w[1:]
        m0, m1 = wd[:-1] * h, wd[1:] * h
        bound = np.maximum(np.abs(w0), np.abs(w1)) + (np.abs(m0) + np.abs(m1)) * (4.0 / 27.0)
        k, c = np.nonzero(bound > best)
        w0, w1, m0, m1 = w0[k, c], w1[k, c], m0[k, c], m1[k, c]
        a = 6 * w0 + 3 * m0 - 6 * w1 + 3 * m1   # p'(s) = a s² + b s + c0
        b = -6 * w0 - 4 * m0 + 6 * w1 - 2 * m1
        c0 = m0
        quadratic = np.abs(a) > 1e-300
        linear = ~quadratic & (np.abs(b) > 1e-300)
        disc = b * b - 4 * a * c0
        with np.errstate(divide='ignore', invalid='ignore'):
            sq = np.sqrt(np.where(quadratic & (disc >= 0), disc, np.nan))
            roots = (np.where(quadratic, (-b + sq) / (2 * a), np.where(linear, -c0 / b, np.nan)),
                     np.where(quadratic, (-b - sq) / (2 * a), np.nan))
        for s in roots:
            inside = (s > 0.0) & (s < 1.0)
            s, cc = s[inside], c[inside]
            s2 = s * s
            s3 = s * s2        # s·s², as numba evaluates the loop's s**3
            p = ((2 * s3 - 3 * s2 + 1) * w0[inside] + (s3 - 2 * s2 + s) * m0[inside]
                 + (-2 * s3 + 3 * s2) * w1[inside] + (s3 - s2) * m1[inside])
            np.maximum.at(best, cc, np.abs(p))
    out[:] = best


def refined_peak_abs(t: np.ndarray, w: np.ndarray, w_dot: np.ndarray) -> np.ndarray:
    """Largest |w| over time per column, between samples from the cubic Hermite interpolant of
    (w, w') — 4th-order accurate, so large time steps do not clip the peak. w: (nt,) or (nt, n)."""
    t = np.ascontiguousarray(t, dtype=float)
    w2 = np.ascontiguousarray(np.asarray(w, float).reshape(t.size, -1))
    wd2 = np.ascontiguousarray(np.asarray(w_dot, float).reshape(t.size, -1))
    out = np.empty(w2.shape[1])
    _hermite_peaks(t, w2, wd2, out)
    return out.reshape(np.shape(w)[1:])


def daf(dynamic_peak: np.ndarray, static_peak: np.ndarray) -> np.ndarray:
    """Eq. (12): R_dyn / R_sta (elementwise). Points with no static response give NaN."""
    dyn = np.asarray(dynamic_peak, float)
    sta = np.asarray(static_peak, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sta > 0, dyn / sta, np.nan)


@dataclass(frozen=True)
class PointResponse:
    """Dynamic and quasi-static peaks (m) and DAF at output points."""

    x: np.ndarray
    y: np.ndarray
    max_dynamic: np.ndarray
    max_static: np.ndarray
    daf: np.ndarray
    history: np.ndarray | None = None  # (nt, k) dynamic displacement of the first k points (m, up)


def point_response(result: SimulationResult, flexibility, x, y=0.0, static_samples: int = 4001,
                   static_correction: bool = True, history_points: int | None = None) -> PointResponse:
    """Peaks and DAF at points (x, y) for one crossing: dynamic from the modal solution (Hermite refined
    between steps) plus, with ``static_correction``, the static contribution of the omitted modes (so the
    dynamic and the quasi-static responses come from the same structural model), quasi-static from
    ``flexibility`` on a dense time grid. ``flexibility``'s output points must be (x, y).

    Both peaks are running maxima over blocks of steps (BLOCK_BYTES of scratch), so memory does not grow
    with steps × points; ``history`` keeps the dynamic displacement of the first ``history_points`` points
    (all when None)."""
    peaks = PointPeaks(result.bridge, flexibility, x, y, result.t.size, result.contact_x.shape[1],
                       static_correction, history_points)
    history = np.empty((result.t.size, peaks.n_history))
    for b, ext in peaks.blocks():
        history[b] = peaks.block(b, ext, result.t[ext], result.xi[ext], result.xi_dot[ext], result.contact_x[ext],
                                 result.contact_y, result.contact_force[ext])
    return peaks.finish(result.traffic, float(result.t[0]), float(result.t[-1]), static_samples, history)


class PointPeaks:
    """The running peaks of :func:`point_response`, block by block (fixed blocks of steps, each with its
    margins ``ext``: samples lo−2 … hi), so a crossing fed in segments gives the numbers of the whole."""

    def __init__(self, bridge, flexibility, x, y, nt: int, nc: int, static_correction: bool = True,
                 history_points: int | None = None) -> None:
        self.x = np.atleast_1d(np.asarray(x, float))
        self.y = np.broadcast_to(np.asarray(y, float), self.x.shape)
        self.flexibility, self.nt, self.nc = flexibility, int(nt), int(nc)
        n = self.x.size
        self.phi = bridge.shapes.values(self.x, self.y)                            # (n, m)
        self.residual = None
        if static_correction:
            retained = ModalStaticFlexibility(bridge, self.x, self.y)
            self.residual = lambda xl, yl: flexibility.at(xl, yl) - retained.at(xl, yl)  # noqa: E731
        self.n_history = n if history_points is None else min(history_points, n)
        self.dyn = np.zeros(n)

    def blocks(self) -> list[tuple[slice, slice]]:
        """(block, ext) pairs: the block's samples and the samples its computation reads."""
        return [(b, slice(max(b.start - 2, 0), min(b.stop + 1, self.nt)))
                for b in time_blocks(self.nt, (8 + 4 * self.nc) * self.x.size * 8)]

    def block(self, b: slice, ext: slice, t: np.ndarray, xi: np.ndarray, xi_dot: np.ndarray, contact_x: np.ndarray,
              contact_y: np.ndarray, contact_force: np.ndarray) -> np.ndarray:
        """Fold block ``b`` into the peaks (arrays: samples ``ext``); returns its history rows (first
        ``n_history`` points, m, up)."""
        n = self.x.size
        # samples lo-2 .. hi: the Hermite intervals from lo-1 to hi-1, with central differences at their ends
        w = xi @ self.phi.T
        w_dot = xi_dot @ self.phi.T
        if self.residual is not None:
            dw = -_loads_response(self.residual, n, contact_x, contact_y, contact_force)
            w += dw
            if dw.shape[0] > 1:
                w_dot += np.gradient(dw, t, axis=0)
        first, stop = max(b.start - 1, 0) - ext.start, b.stop - ext.start
        self.dyn = np.maximum(self.dyn, refined_peak_abs(t[first:stop], w[first:stop], w_dot[first:stop]))
        return w[b.start - ext.start:stop, :self.n_history]

    def finish(self, traffic: Traffic, t_first: float, t_last: float, static_samples: int = 4001,
               history: np.ndarray | None = None) -> PointResponse:
        """The PointResponse: the dynamic peaks folded so far, the quasi-static ones over a dense grid."""
        t_dense = np.linspace(t_first, t_last, max(static_samples, self.nt))
        sta = np.zeros(self.x.size)
        for b in time_blocks(t_dense.size, (4 * self.nc + 2) * self.x.size * 8):
            sta = np.maximum(sta, np.max(np.abs(quasi_static_response(self.flexibility, traffic, t_dense[b])),
                                         axis=0))
        return PointResponse(x=self.x, y=np.asarray(self.y), max_dynamic=self.dyn, max_static=sta,
                             daf=daf(self.dyn, sta), history=history)


# ----------------------------------------------------------------------------- participation
@dataclass(frozen=True)
class Participation:
    """Modal participation of one response history (Eq. 7, 8, 11 as read in docs/paper.md)."""

    rms: np.ndarray        # (n_nodes, m) RMS_r^i
    mps: np.ndarray        # (m,) share of each mode in the whole-structure deflection
    mpn: np.ndarray        # (m,) share over the chosen node set
    mpn_field: np.ndarray  # (n_nodes, m) RMS_r^i / Σ_{i∈set} Σ_r RMS_r^i

    def cumulative(self, shares: np.ndarray | None = None) -> np.ndarray:
        """Eq. (11): cumulative share of the first n_e modes (in mode order)."""
        return np.cumsum(self.mps if shares is None else shares)


def modal_participation(xi: np.ndarray, node_values: np.ndarray, node_set=None,
                        mean_square: np.ndarray | None = None) -> Participation:
    """MPS/MPN from modal coordinates xi (nt, m) and unity-scaled ordinates at nodes (n_nodes, m); or from
    ``mean_square`` (m,), the mean of xi² over time, when the history was folded as it ran (xi ignored)."""
    phi = np.asarray(node_values, float)
    if mean_square is None:
        mean_square = np.mean(np.asarray(xi, float)**2, axis=0)
    rms = np.abs(phi) * np.sqrt(mean_square)[None, :]
    total = rms.sum()
    if not total > 0:
        raise ValueError("modal participation: the response is identically zero")
    sel = np.arange(phi.shape[0]) if node_set is None else np.asarray(node_set)
    part = rms[sel]
    denom = part.sum()
    return Participation(rms=rms, mps=rms.sum(axis=0) / total, mpn=part.sum(axis=0) / denom,
                         mpn_field=rms / denom)


def select_modes(shares: np.ndarray, threshold: float = 0.995) -> np.ndarray:
    """Fewest modes whose summed share reaches ``threshold``; returned in ascending mode order."""
    shares = np.asarray(shares, float)
    if not 0 < threshold <= 1:
        raise FieldError("modes.threshold", f"must be in (0, 1], got {threshold}")
    order = np.argsort(-shares, kind="stable")
    n = int(np.searchsorted(np.cumsum(shares[order]), threshold * shares.sum() - 1e-15) + 1)
    return np.sort(order[:min(n, shares.size)])


# ----------------------------------------------------------------------------- DAC
def displacement_amplitude(mpn_field: np.ndarray, modal_mass: np.ndarray, omega: np.ndarray,
                           vehicle_omega: np.ndarray, zeta: np.ndarray | None = None) -> np.ndarray:
    """Eq. (13) per node: Σ_v Σ_r MPN_r^i / (M_r |ω_r² − ω_v²|_ζ), (n_nodes,). ω in rad/s."""
    omega = np.asarray(omega, float)
    zeta = np.zeros_like(omega) if zeta is None else np.asarray(zeta, float)
    wv = np.atleast_1d(np.asarray(vehicle_omega, float))
    if wv.size == 0:
        wv = np.zeros(1)  # a moving force: static receptance
    den = np.sqrt((omega[None, :]**2 - wv[:, None]**2)**2 + (2 * zeta[None, :] * omega[None, :] * wv[:, None])**2)
    den = np.maximum(den, 1e-12 * omega[None, :]**2)
    recept = (1.0 / (np.asarray(modal_mass, float)[None, :] * den)).sum(axis=0)  # (m,)
    return np.asarray(mpn_field, float) @ recept


def dac(amplitude: np.ndarray, reference: int) -> np.ndarray:
    """Eq. (14): DA_i / DA_ref (NaN everywhere when the reference has no amplitude: a point at a support)."""
    amplitude = np.asarray(amplitude, float)
    ref = float(amplitude[reference])
    if not (math.isfinite(ref) and ref > 0):
        return np.full(amplitude.shape, np.nan)
    return amplitude / ref


def corrected_daf(daf_field: np.ndarray, dac_field: np.ndarray) -> np.ndarray:
    """Project choice: DAF*_i = 1 + (DAF_i − 1)·DAC_i."""
    return 1.0 + (np.asarray(daf_field, float) - 1.0) * np.asarray(dac_field, float)
