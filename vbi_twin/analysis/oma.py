"""Operational modal analysis: covariance-driven SSI with a stabilisation diagram, FDD as a cross-check.

Pure numerics on sampled outputs ``y`` (n_channels, n) with a validity mask (no ROS, no bags; the bag
reading is in :mod:`vbi_twin.analysis.modes`). Public API::

    from vbi_twin.analysis.oma import OmaSettings, identify_modes
    result = identify_modes(y, valid, fs, OmaSettings(block_rows=50, max_order=40))
    for mode in result.modes:
        print(mode.frequency_hz, mode.frequency_std_hz, mode.damping_ratio, mode.shape)

The steps:

1. **Output covariances** ``R_i = E[y(t+i) y(t)ᵀ]`` for lags 0..2s−1, over the pairs of samples that are
   both valid (a mask, so gaps and vehicle events are left out without cutting the record into pieces).
   Each channel's mean over its valid samples is removed block by block.
2. **SSI-cov** (Peeters & De Roeck 1999): the block Toeplitz matrix of ``R_1..R_{2s−1}`` (s block rows)
   is factored by SVD; for each model order n the observability matrix ``O = U_n S_n^½`` gives
   ``A = O↑⁺ O↓`` and ``C = O[:l]``; the eigenvalues λ of A are the discrete poles, μ = fs·ln λ the
   continuous ones: natural frequency |μ|/2π, damping ratio −Re μ/|μ|, shape C ψ.
3. **Stabilisation diagram**: a pole at order n is *stable* when a pole at order n − 2 lies within
   ``stable_df`` in frequency, ``stable_dz`` in damping (relative) and has MAC ≥ ``stable_mac``.
4. **Clustering**: the stable poles (within the frequency band and 0 < ζ < ``max_damping``) are grouped
   by average-linkage hierarchical clustering on d = |Δf|/f + (1 − MAC), cut at ``cluster_distance``; a
   cluster is a mode when it holds poles of at least ``min_cluster_fraction`` of the orders. The mode's
   frequency and damping are the medians of its poles (one per order), its shape their aligned mean.
5. **Estimate and uncertainty by batch means**: the valid samples are split into ``n_blocks``
   consecutive blocks of equal size; each block's covariances go through step 2 and each mode takes the
   median over the orders of the block's poles near it (within 3 %, MAC ≥ 0.8). The reported frequency
   and damping are the means of the block values and their stds std/√(blocks found), so estimate and
   uncertainty come from the same numbers (the whole record's clustered median, which defines the mode
   and its shape, can sit a few of those stds away where the diagram splits a pole; it is kept when
   fewer than 3 blocks find the mode, with a NaN std).
6. **FDD** (Brincker et al. 2001): the cross-spectral matrix from the same masked correlations
   (Blackman–Tukey, Hann lag window of ``fdd_segment_s``/2), its first singular value and vector at each
   frequency; per mode the peak of the first singular value nearest
   the SSI frequency (parabolic refinement in log) and the MAC of its singular vector with the SSI shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vbi_twin.errors import FieldError


@dataclass(frozen=True)
class OmaSettings:
    """SSI-cov settings. block_rows: s (lags up to 2s − 1; None: fs/(2·f_min), half a period of the lowest
    frequency kept, at least max_order/l + 1, at most 300: longer lags add estimation noise, which splits
    poles); orders: min_order..max_order step 2 (system orders); f_min_hz / f_max_hz: the band of
    the modes kept (Hz; None: 0.45·fs); stable_*: stabilisation criteria (relative frequency, relative
    damping, MAC); max_damping: poles with ζ above this are spurious; cluster_distance: cut of the
    clustering (d = |Δf|/f + 1 − MAC); min_cluster_fraction: a mode needs stable poles at this share of
    the orders; n_blocks: blocks for the uncertainty; fdd_segment_s: twice the FDD's longest lag (s)."""

    block_rows: int | None = None
    min_order: int = 4
    max_order: int = 40
    f_min_hz: float = 0.5
    f_max_hz: float | None = None
    stable_df: float = 0.01
    stable_dz: float = 0.1
    stable_mac: float = 0.98
    max_damping: float = 0.2
    cluster_distance: float = 0.02
    min_cluster_fraction: float = 0.5
    n_blocks: int = 8
    fdd_segment_s: float = 16.0

    def validate(self, fs: float, n_channels: int) -> None:
        """FieldError naming the bad setting and its range."""
        if not (2 <= self.min_order <= self.max_order <= 400):
            raise FieldError('max_order', f'need 2 ≤ min_order ≤ max_order ≤ 400, got {self.min_order}, '
                                          f'{self.max_order}')
        if not (math.isfinite(self.f_min_hz) and 0 <= self.f_min_hz < fs / 2):
            raise FieldError('f_min_hz', f'must be in [0, {fs / 2:g}) Hz, got {self.f_min_hz}')
        if self.f_max_hz is not None and not (self.f_min_hz < self.f_max_hz <= fs / 2):
            raise FieldError('f_max_hz', f'must be in ({self.f_min_hz:g}, {fs / 2:g}] Hz, got {self.f_max_hz}')
        if self.block_rows is not None and not (1 <= self.block_rows <= 2000):
            raise FieldError('block_rows', f'must be in [1, 2000], got {self.block_rows}')
        if self.block_rows is not None and self.block_rows * n_channels < self.max_order:
            raise FieldError('max_order', f'{self.max_order} exceeds block_rows × channels = '
                                          f'{self.block_rows * n_channels}')
        if not 2 <= self.n_blocks <= 100:
            raise FieldError('n_blocks', f'must be in [2, 100], got {self.n_blocks}')

    def rows(self, fs: float, n_channels: int) -> int:
        """The number of block rows s used at rate fs."""
        if self.block_rows is not None:
            return self.block_rows
        low = max(self.f_min_hz, 0.5)
        return int(min(300, max(math.ceil(self.max_order / n_channels) + 1, math.ceil(fs / (2 * low)))))

    def band(self, fs: float) -> tuple[float, float]:
        """(f_min, f_max) of the modes kept, Hz."""
        return self.f_min_hz, self.f_max_hz if self.f_max_hz is not None else 0.45 * fs


@dataclass(frozen=True)
class Poles:
    """The poles of one model order: natural frequency (Hz), damping ratio, shapes (l, k) real-normalised,
    and which are stable against the order below."""

    order: int
    frequency_hz: np.ndarray
    damping: np.ndarray
    shapes: np.ndarray
    stable: np.ndarray


@dataclass
class Mode:
    """One identified mode: frequency (Hz), damping ratio, shape per channel (max |.| = 1, its largest
    entry positive), their stds from the scatter between blocks (NaN: found in fewer than 3 blocks), the
    count of orders in its cluster and blocks it was found in, and the FDD cross-check."""

    frequency_hz: float
    damping_ratio: float
    shape: np.ndarray
    frequency_std_hz: float = math.nan
    damping_std: float = math.nan
    shape_std: np.ndarray = field(default_factory=lambda: np.zeros(0))
    orders: int = 0
    blocks: int = 0
    fdd_frequency_hz: float = math.nan
    mac_fdd: float = math.nan
    poles: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)   # (order, f) of its cluster


@dataclass
class OmaResult:
    """The modes (ascending frequency), every order's poles (the stabilisation diagram), the FDD first
    singular value spectrum (f Hz, s1), the rate, the block rows and what was used."""

    modes: list[Mode]
    diagram: list[Poles]
    fdd_hz: np.ndarray
    fdd_s1: np.ndarray
    fs: float
    block_rows: int
    used_s: float
    blocks: int


def mac_vectors(a: np.ndarray, b: np.ndarray) -> float:
    """MAC of two (possibly complex) vectors, in [0, 1]."""
    num = abs(np.vdot(a, b)) ** 2
    den = float(np.vdot(a, a).real * np.vdot(b, b).real)
    return float(num / den) if den > 0 else 0.0


def _mac_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """MAC between the columns of a (l, n) and b (l, m): (n, m)."""
    num = np.abs(a.conj().T @ b) ** 2
    den = np.outer(np.sum(np.abs(a) ** 2, axis=0), np.sum(np.abs(b) ** 2, axis=0))
    return num / np.where(den > 0, den, 1.0)


def real_shape(phi: np.ndarray) -> np.ndarray:
    """A complex shape rotated to its best real approximation, scaled to max |.| = 1, largest entry > 0."""
    phi = np.asarray(phi)
    if np.iscomplexobj(phi):
        # the rotation maximising the real part's norm: half the angle of Σ φ²
        phi = (phi * np.exp(-0.5j * np.angle(np.sum(phi * phi)))).real
    k = int(np.argmax(np.abs(phi)))
    scale = phi[k] if phi[k] != 0 else 1.0
    return np.asarray(phi / scale, dtype=float)


# ------------------------------------------------------------------------------------------------
# covariances

def covariances(y: np.ndarray, valid: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """(R (max_lag+1, l, l), pairs (max_lag+1,)): R_i = mean of y(t+i) y(t)ᵀ over the t where both
    samples are valid, each channel's valid mean removed first; pairs counts them."""
    y = np.asarray(y, float)
    valid = np.asarray(valid, bool) & np.all(np.isfinite(y), axis=0)
    n = y.shape[1]
    mean = y[:, valid].mean(axis=1, keepdims=True) if valid.any() else np.zeros((y.shape[0], 1))
    y0 = np.where(valid, y - mean, 0.0)
    m = valid.astype(float)
    lags = min(max_lag, n - 1)
    out = np.zeros((max_lag + 1, y.shape[0], y.shape[0]))
    pairs = np.zeros(max_lag + 1)
    for i in range(lags + 1):
        pairs[i] = float(m[i:] @ m[:n - i])
        if pairs[i] > 0:
            out[i] = (y0[:, i:] @ y0[:, :n - i].T) / pairs[i]
    return out, pairs


def block_covariances(y: np.ndarray, valid: np.ndarray, max_lag: int, n_blocks: int
                      ) -> tuple[np.ndarray, list[np.ndarray]]:
    """The whole record's covariances (the pair-weighted mean of the blocks') and each block's: the valid
    samples are split into ``n_blocks`` consecutive runs of equal count."""
    idx = np.flatnonzero(valid)
    if idx.size < n_blocks * (2 * max_lag + 2):
        raise FieldError('record', f'{idx.size} valid samples: too few for {n_blocks} blocks of lags up to '
                                   f'{max_lag} (need {n_blocks * (2 * max_lag + 2)})')
    cuts = idx[np.linspace(0, idx.size, n_blocks + 1).astype(int)[1:-1]]
    edges = [0, *cuts.tolist(), valid.size]
    blocks, weights = [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        r, pairs = covariances(y[:, lo:hi], valid[lo:hi], max_lag)
        blocks.append(r)
        weights.append(pairs)
    w = np.array(weights)
    total = np.sum([r * wi[:, None, None] for r, wi in zip(blocks, w, strict=True)], axis=0)
    return total / np.where(w.sum(axis=0) > 0, w.sum(axis=0), 1.0)[:, None, None], blocks


# ------------------------------------------------------------------------------------------------
# SSI-cov

def ssi_cov(r: np.ndarray, fs: float, block_rows: int, orders: range) -> list[Poles]:
    """The poles of every order in ``orders`` (even) from covariances r (≥ 2s lags); none marked stable
    (:func:`mark_stable` does)."""
    s = block_rows
    l = r.shape[1]
    if r.shape[0] < 2 * s:
        raise FieldError('block_rows', f'needs covariances up to lag {2 * s - 1}, got {r.shape[0] - 1}')
    toeplitz = np.empty((s * l, s * l))
    for i in range(s):
        for j in range(s):
            toeplitz[i * l:(i + 1) * l, j * l:(j + 1) * l] = r[s + i - j]
    u, sv, _ = np.linalg.svd(toeplitz)
    out: list[Poles] = []
    for n in orders:
        n = min(n, s * l - l)
        obs = u[:, :n] * np.sqrt(sv[:n])
        a = np.linalg.lstsq(obs[:-l], obs[l:], rcond=None)[0]
        lam, psi = np.linalg.eig(a)
        keep = lam.imag > 0                   # one of each conjugate pair (real poles are not modes)
        lam, psi = lam[keep], psi[:, keep]
        mu = np.log(lam) * fs
        freq = np.abs(mu) / (2 * np.pi)
        zeta = -mu.real / np.abs(mu)
        phi = obs[:l] @ psi
        order = np.argsort(freq)
        freq, zeta, phi = freq[order], zeta[order], phi[:, order]
        shapes = np.column_stack([real_shape(phi[:, k]) for k in range(phi.shape[1])]) if phi.shape[1] else \
            np.zeros((l, 0))
        out.append(Poles(n, freq, zeta, shapes, np.zeros(freq.size, bool)))
    return out


def mark_stable(diagram: list[Poles], settings: OmaSettings) -> list[Poles]:
    """The diagram with each pole marked stable against the order below (module docstring, step 3)."""
    out: list[Poles] = []
    for i, p in enumerate(diagram):
        stable = np.zeros(p.frequency_hz.size, bool)
        if i > 0 and diagram[i - 1].frequency_hz.size and p.frequency_hz.size:
            q = diagram[i - 1]
            macs = _mac_matrix(p.shapes, q.shapes)
            for k in range(p.frequency_hz.size):
                j = int(np.argmin(np.abs(q.frequency_hz - p.frequency_hz[k])))
                df = abs(q.frequency_hz[j] - p.frequency_hz[k]) / p.frequency_hz[k]
                dz = abs(q.damping[j] - p.damping[k]) / max(abs(p.damping[k]), 1e-12)
                stable[k] = df < settings.stable_df and dz < settings.stable_dz and macs[k, j] >= settings.stable_mac
        out.append(Poles(p.order, p.frequency_hz, p.damping, p.shapes, stable))
    return out


def _candidates(diagram: list[Poles], settings: OmaSettings, fs: float, stable_only: bool = True
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(order index, f, ζ, shapes (l, k)) of the poles in the band with plausible damping."""
    f_lo, f_hi = settings.band(fs)
    rows, fr, zs, sh = [], [], [], []
    for i, p in enumerate(diagram):
        ok = (p.frequency_hz >= f_lo) & (p.frequency_hz <= f_hi) & (p.damping > 0) & (p.damping < settings.max_damping)
        if stable_only:
            ok &= p.stable
        for k in np.flatnonzero(ok):
            rows.append(i)
            fr.append(p.frequency_hz[k])
            zs.append(p.damping[k])
            sh.append(p.shapes[:, k])
    l = diagram[0].shapes.shape[0] if diagram else 0
    return (np.array(rows, int), np.array(fr), np.array(zs),
            np.column_stack(sh) if sh else np.zeros((l, 0)))


def _align(shapes: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Columns of ``shapes`` with their sign flipped to agree with ``reference``."""
    signs = np.sign(reference @ shapes)
    return shapes * np.where(signs == 0, 1.0, signs)


def cluster_modes(diagram: list[Poles], settings: OmaSettings, fs: float) -> list[Mode]:
    """The modes of a stabilisation diagram: clusters of stable poles (module docstring, step 4)."""
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform
    rows, fr, zs, sh = _candidates(diagram, settings, fs)
    if fr.size < 2:
        return []
    d = np.abs(fr[:, None] - fr[None, :]) / np.maximum(fr[:, None], fr[None, :]) + 1.0 - _mac_matrix(sh, sh)
    np.fill_diagonal(d, 0.0)
    labels = fcluster(linkage(squareform(np.maximum(d, 0.0), checks=False), method='average'),
                      settings.cluster_distance, criterion='distance')
    need = max(2, int(math.ceil(settings.min_cluster_fraction * len(diagram))))
    modes: list[Mode] = []
    for label in np.unique(labels):
        members = np.flatnonzero(labels == label)
        median_f = float(np.median(fr[members]))
        best: dict[int, int] = {}                   # one pole per order: the nearest to the median
        for k in members:
            if rows[k] not in best or abs(fr[k] - median_f) < abs(fr[best[rows[k]]] - median_f):
                best[rows[k]] = k
        if len(best) < need:
            continue
        chosen = np.array(sorted(best.values()))
        ref = sh[:, chosen[np.argmin(np.abs(fr[chosen] - median_f))]]
        shape = real_shape(_align(sh[:, chosen], ref).mean(axis=1))
        modes.append(Mode(float(np.median(fr[chosen])), float(np.median(zs[chosen])), shape, orders=len(chosen),
                          poles=np.column_stack([[diagram[i].order for i in rows[chosen]], fr[chosen]])))
    modes.sort(key=lambda m: m.frequency_hz)
    return _merge_close(modes)


def _merge_close(modes: list[Mode]) -> list[Mode]:
    """Drop a mode within 1 % in frequency and MAC > 0.9 of a mode with more orders (a split cluster)."""
    out: list[Mode] = []
    for m in sorted(modes, key=lambda m: -m.orders):
        if any(abs(m.frequency_hz - o.frequency_hz) < 0.01 * o.frequency_hz and mac_vectors(m.shape, o.shape) > 0.9
               for o in out):
            continue
        out.append(m)
    return sorted(out, key=lambda m: m.frequency_hz)


def _block_estimate(diagram: list[Poles], mode: Mode, settings: OmaSettings, fs: float
                    ) -> tuple[float, float, np.ndarray] | None:
    """(f, ζ, shape) of ``mode`` in one block's diagram: the median over the orders of the nearest pole
    within 3 % in frequency with MAC ≥ 0.8, or None when fewer than a quarter of the orders have one."""
    f, zs, shapes = [], [], []
    f_lo, f_hi = settings.band(fs)
    for p in diagram:
        ok = (p.damping > 0) & (p.damping < settings.max_damping) & (p.frequency_hz >= f_lo) & (p.frequency_hz <= f_hi)
        if not ok.any():
            continue
        idx = np.flatnonzero(ok)
        rel = np.abs(p.frequency_hz[idx] - mode.frequency_hz) / mode.frequency_hz
        k = idx[int(np.argmin(rel))]
        if rel.min() < 0.03 and mac_vectors(p.shapes[:, k], mode.shape) >= 0.8:
            f.append(p.frequency_hz[k])
            zs.append(p.damping[k])
            shapes.append(p.shapes[:, k])
    if len(f) < max(2, len(diagram) // 4):
        return None
    aligned = _align(np.column_stack(shapes), mode.shape)
    return float(np.median(f)), float(np.median(zs)), np.median(aligned, axis=1)


def fdd_spectrum(y: np.ndarray, valid: np.ndarray, fs: float, segment_s: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f Hz, first singular value s1(f), first singular vector (nf, l)) of the cross-spectral matrix
    estimated as the Fourier transform of the masked correlation functions (Blackman–Tukey: lags up to
    L = segment_s·fs/2 under a Hann lag window, frequency step fs/2L). The correlations, like SSI's, use
    only pairs of valid samples, so scattered drops and holes need no fully valid segment."""
    l, n = y.shape
    ok = np.asarray(valid, bool) & np.all(np.isfinite(y), axis=0)
    lags = int(max(8, min(round(segment_s * fs / 2), n // 4)))
    nfft = 1 << int(math.ceil(math.log2(n + lags + 1)))
    mean = y[:, ok].mean(axis=1, keepdims=True) if ok.any() else np.zeros((l, 1))
    spectra = np.fft.rfft(np.where(ok, y - mean, 0.0), nfft, axis=1)
    mask = np.fft.rfft(ok.astype(float), nfft)
    pairs = np.fft.irfft(mask * mask.conj(), nfft)[:lags + 1]
    pairs = np.where(pairs > 0.5, pairs, np.inf)
    r = np.zeros((lags + 1, l, l))
    for i in range(l):
        for j in range(l):                      # R_ij(τ) = mean y_i(t+τ) y_j(t) over valid pairs
            r[:, i, j] = np.fft.irfft(spectra[i] * spectra[j].conj(), nfft)[:lags + 1] / pairs
    window = 0.5 * (1 + np.cos(np.pi * np.arange(lags + 1) / lags))
    seq = np.zeros((2 * lags, l, l))
    seq[:lags + 1] = r * window[:, None, None]
    seq[lags + 1:] = np.transpose(seq[1:lags][::-1], (0, 2, 1))      # R(−τ) = R(τ)ᵀ
    g = np.fft.fft(seq, axis=0)[:lags + 1] / fs
    freqs = np.arange(lags + 1) * fs / (2 * lags)
    if not ok.any():
        return freqs, np.zeros(lags + 1), np.zeros((lags + 1, l))
    u, sv, _ = np.linalg.svd(g)
    return freqs, sv[:, 0], u[:, :, 0]


def _fdd_peak(freqs: np.ndarray, s1: np.ndarray, vectors: np.ndarray, f0: float) -> tuple[float, np.ndarray]:
    """The local maximum of s1 nearest f0 (within ±10 % or 3 bins), refined by a parabola in log s1."""
    df = freqs[1] - freqs[0]
    width = max(0.1 * f0, 3 * df)
    idx = np.flatnonzero((freqs > f0 - width) & (freqs < f0 + width))
    idx = idx[(idx > 0) & (idx < freqs.size - 1)]
    if idx.size == 0 or not np.any(s1[idx] > 0):
        return math.nan, np.zeros(vectors.shape[1])
    k = int(idx[np.argmax(s1[idx])])
    a, b, c = np.log(np.maximum(s1[k - 1:k + 2], 1e-300))
    denom = a - 2 * b + c
    shift = 0.5 * (a - c) / denom if denom < 0 else 0.0
    return float(freqs[k] + shift * df), vectors[k]


def identify_modes(y: np.ndarray, valid: np.ndarray, fs: float, settings: OmaSettings | None = None) -> OmaResult:
    """SSI-cov modes of outputs ``y`` (l, n) sampled at ``fs`` Hz, using the samples where ``valid``;
    stds from the scatter between blocks and the FDD cross-check (module docstring)."""
    settings = settings or OmaSettings()
    y = np.atleast_2d(np.asarray(y, float))
    valid = np.asarray(valid, bool)
    if valid.shape != (y.shape[1],):
        raise FieldError('valid', f'must have one entry per sample ({y.shape[1]}), got shape {valid.shape}')
    if not (math.isfinite(fs) and fs > 0):
        raise FieldError('rate', f'must be > 0 Hz, got {fs}')
    l = y.shape[0]
    settings.validate(fs, l)
    s = settings.rows(fs, l)
    orders = range(settings.min_order + settings.min_order % 2, min(settings.max_order, s * l - l) + 1, 2)
    total, blocks = block_covariances(y, valid, 2 * s, settings.n_blocks)
    diagram = mark_stable(ssi_cov(total, fs, s, orders), settings)
    modes = cluster_modes(diagram, settings, fs)
    block_diagrams = [ssi_cov(r, fs, s, orders) for r in blocks]
    for mode in modes:
        found = [e for e in (_block_estimate(d, mode, settings, fs) for d in block_diagrams) if e is not None]
        mode.blocks = len(found)
        if len(found) >= 3:                   # batch means: the estimate and its std from the same blocks
            root = math.sqrt(len(found))
            mode.frequency_hz = float(np.mean([e[0] for e in found]))
            mode.damping_ratio = float(np.mean([e[1] for e in found]))
            mode.frequency_std_hz = float(np.std([e[0] for e in found], ddof=1) / root)
            mode.damping_std = float(np.std([e[1] for e in found], ddof=1) / root)
            mode.shape_std = np.std(np.column_stack([e[2] for e in found]), axis=1, ddof=1) / root
    freqs, s1, vectors = fdd_spectrum(y, valid, fs, settings.fdd_segment_s)
    for mode in modes:
        f, v = _fdd_peak(freqs, s1, vectors, mode.frequency_hz)
        mode.fdd_frequency_hz = f
        mode.mac_fdd = mac_vectors(v, mode.shape) if math.isfinite(f) else math.nan
    return OmaResult(modes, diagram, freqs, s1, fs, s, float(np.count_nonzero(valid)) / fs, settings.n_blocks)


def summary_json(mode: Mode, sensors: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """The ``bag modes --json`` fields of one mode that OMA alone gives (NaN → null)."""
    def num(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None
    return {'frequency_hz': num(mode.frequency_hz), 'frequency_std_hz': num(mode.frequency_std_hz),
            'damping_ratio': num(mode.damping_ratio), 'damping_std': num(mode.damping_std),
            'shape': {name: num(float(v)) for name, v in zip(sensors, mode.shape, strict=True)},
            'shape_std': {name: num(float(v)) for name, v in zip(sensors, mode.shape_std, strict=False)},
            'orders': mode.orders, 'blocks': mode.blocks, 'fdd_frequency_hz': num(mode.fdd_frequency_hz),
            'mac_fdd': num(mode.mac_fdd)}
