"""Modal analysis of the FE beam: eigen-solution, unity scaling (Eq. 1, docs/paper.md), damping, mode shapes.

- ``modal_analysis(beam, n_modes, damping=None, *, solver='auto')`` solves K φ = ω² M φ: dense
  ``scipy.linalg.eigh(subset_by_index)`` up to ``DENSE_LIMIT`` DOFs, sparse shift-invert
  ``scipy.sparse.linalg.eigsh`` (σ slightly below 0, σ = -0.01·ω₁² estimate) above it. Both work on the
  shift-inverted problem, so low frequencies carry full relative accuracy (~1e-13).
- Modes are mass-normalised, then unity-scaled: DMX_r is the largest |vertical ordinate| of the
  mass-normalised mode over the deck grid (centreline w and the edges w ± (b/2)·θ at every node); the
  unity-scaled mode is φ_r / DMX_r (largest |ordinate| exactly 1), modal mass 1/DMX_r² (kg). Sign: the
  first deck-grid ordinate along x with |value| ≥ 0.55 is positive. Repeated eigenvalues (e.g. twin end
  spans in torsion) are rotated to a solver-independent basis localised on the decoupled parts.
- Damping input (refinement of the contract): ``None`` (undamped), a float (the same ratio for every
  mode), a sequence of per-mode ratios (length n_modes), or a :class:`Damping` (``Damping.rayleigh``
  from two modal ratios, optionally counted among modes of one ``mode_kind``; ``Damping.rayleigh_ab`` from
  α, β; ``Damping.modal`` per mode). ``damping_ratios(damping, omega, kind)`` resolves any of them.
  ``rayleigh_coefficients(omega_i, omega_j, zeta_i, zeta_j) -> (alpha, beta)`` (or with two pairs) with
  C = αM + βK, so ζ(ω) = α/(2ω) + βω/2.
- Each mode is labelled 'bending' or 'torsion' by its share of kinetic energy in the θ DOFs (> 0.5 →
  torsion); ``ModalBasis.kind`` holds the labels.
- ``BeamModeShapes`` carries ``node_width`` and ``support_x`` (span ends) besides the contract's
  ``node_x``/``values``/``slopes``/``on_deck``/``node_values``/``select``; ``nodal`` is (n_nodes, 3, m).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla

from vbi_twin.errors import FieldError
from vbi_twin.model.beam import DOFS_PER_NODE, BeamModel, shape_function_matrix
from vbi_twin.model.jit import kernel

__all__ = [
    'BeamModeShapes',
    'DENSE_LIMIT',
    'Damping',
    'ModalBasis',
    'ModeShapes',
    'damping_ratios',
    'deck_grid_dmx',
    'first_large_sign',
    'modal_analysis',
    'rayleigh_coefficients',
]

ROUNDOFF_WARN = 1e-5  # relative frequency error above which modal_analysis warns
DENSE_LIMIT = 600  # DOFs; above it the sparse shift-invert Lanczos solver is used


@runtime_checkable
class ModeShapes(Protocol):
    """Unity-scaled vertical mode shapes over the deck."""

    node_x: np.ndarray

    def values(self, x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
        """(n, m) vertical ordinate at (x, y); 0 off the deck."""
        ...

    def slopes(self, x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
        """(n, m) ∂/∂x of the ordinate (1/m); 0 off the deck."""
        ...

    def curvatures(self, x: np.ndarray) -> np.ndarray:
        """(n, m) curvature ∂²w/∂x² of the centreline ordinate (1/m²), the bending strain of a fibre z from
        the neutral axis being −z·w″; 0 off the deck."""
        ...

    def on_deck(self, x: np.ndarray) -> np.ndarray:
        """(n,) bool."""
        ...

    def node_values(self, y: float = 0.0) -> np.ndarray:
        """(n_nodes, m) ordinates at the deck nodes on line y."""
        ...

    def select(self, indices: Sequence[int]) -> ModeShapes:
        """The same shapes restricted to the given modes."""
        ...


@kernel
def _hermite_interpolate(node_x, nodal, x, y, derivative, out):
    """out[k] = ordinate (derivative 0) or its ∂/∂x (1) of every mode at (x[k], y[k]): Hermite cubic w
    from (w, w') and linear θ, w + y·θ; zero off the deck. Same shape functions as
    ``beam.shape_function_matrix``. Compiled, this loop costs about 1 µs for the few points a ROS step
    asks; interpreted, a run uses the array form below (the same operations per point, bit for bit)."""
    n_el = node_x.size - 1
    m = nodal.shape[2]
    for k in range(x.size):
        xk = x[k]
        if xk < node_x[0] or xk > node_x[-1]:
            for r in range(m):
                out[k, r] = 0.0
            continue
        e = min(max(np.searchsorted(node_x, xk, side='right') - 1, 0), n_el - 1)
        h = node_x[e + 1] - node_x[e]
        s = (xk - node_x[e]) / h
        s2 = s * s
        s3 = s2 * s
        yk = y[k]
        if derivative == 0:
            n0, n1, n2 = 1.0 - 3.0 * s2 + 2.0 * s3, h * (s - 2.0 * s2 + s3), yk * (1.0 - s)
            n3, n4, n5 = 3.0 * s2 - 2.0 * s3, h * (s3 - s2), yk * s
        else:
            n0, n1, n2 = (6.0 * s2 - 6.0 * s) / h, 1.0 - 4.0 * s + 3.0 * s2, -yk / h
            n3, n4, n5 = (6.0 * s - 6.0 * s2) / h, 3.0 * s2 - 2.0 * s, yk / h
        for r in range(m):
            out[k, r] = (n0 * nodal[e, 0, r] + n1 * nodal[e, 1, r] + n2 * nodal[e, 2, r]
                         + n3 * nodal[e + 1, 0, r] + n4 * nodal[e + 1, 1, r] + n5 * nodal[e + 1, 2, r])


INTERPOLATION_BLOCK = 4096   # points per block of the array form (bounded scratch)


@_hermite_interpolate.interpreted
def _hermite_interpolate_arrays(node_x, nodal, x, y, derivative, out):
    """:func:`_hermite_interpolate` in numpy array operations, for interpreted runs (the loop, interpreted,
    costs about 40 µs a point over 10 modes; this form, under 1 µs)."""
    n_el = node_x.size - 1
    for lo in range(0, x.size, INTERPOLATION_BLOCK):
        hi = min(x.size, lo + INTERPOLATION_BLOCK)
        xk, yk = x[lo:hi], y[lo:hi]
        off = (xk < node_x[0]) | (xk > node_x[-1])
        e = np.minimum(np.maximum(np.searchsorted(node_x, xk, side='right') - 1, 0), n_el - 1)
        h = node_x[e + 1] - node_x[e]
        s = (xk - node_x[e]) / h
        s2 = s * s
        s3 = s2 * s
        if derivative == 0:
            n = (1.0 - 3.0 * s2 + 2.0 * s3, h * (s - 2.0 * s2 + s3), yk * (1.0 - s),
                 3.0 * s2 - 2.0 * s3, h * (s3 - s2), yk * s)
        else:
            n = ((6.0 * s2 - 6.0 * s) / h, 1.0 - 4.0 * s + 3.0 * s2, -yk / h,
                 (6.0 * s - 6.0 * s2) / h, 3.0 * s2 - 2.0 * s, yk / h)
        block = n[0][:, None] * nodal[e, 0]
        for i in range(1, 6):
            block += n[i][:, None] * nodal[e + i // 3, i % 3]
        block[off] = 0.0
        out[lo:hi] = block


@dataclass(frozen=True, eq=False)
class BeamModeShapes:
    """Hermite-interpolated mode shapes of the FE beam.

    node_x: (n_nodes,) m; nodal: (n_nodes, 3, m) unity-scaled nodal values of [w, w', θ] per mode.
    values(x, y) = w + y·θ (Hermite cubic w from w and w', linear θ), slopes = ∂/∂x of the same.
    Optional metadata (used by export_modes): node_width (n_nodes,) deck width b (m), support_x (m).
    """

    node_x: np.ndarray
    nodal: np.ndarray
    node_width: np.ndarray | None = None
    support_x: np.ndarray | None = None

    def __post_init__(self) -> None:
        nodal = np.ascontiguousarray(self.nodal, dtype=float)
        object.__setattr__(self, 'nodal', nodal)
        object.__setattr__(self, 'node_x', np.asarray(self.node_x, dtype=float))

    @property
    def n_modes(self) -> int:
        """Number of modes."""
        return int(self.nodal.shape[2])

    @property
    def length(self) -> float:
        """Deck length, m."""
        return float(self.node_x[-1])

    def _interp(self, x: np.ndarray, y: np.ndarray | float, derivative: int) -> np.ndarray:
        x = np.atleast_1d(np.asarray(x, dtype=float))
        yb = np.ascontiguousarray(np.broadcast_to(np.asarray(y, dtype=float), x.shape).ravel())
        out = np.empty((x.size, self.nodal.shape[2]))
        _hermite_interpolate(self.node_x, self.nodal, np.ascontiguousarray(x.ravel()), yb, derivative, out)
        return out

    def values(self, x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
        """(n, m) unity-scaled vertical ordinate w + y·θ at points x (m), offsets y (m, broadcastable)."""
        return self._interp(x, y, 0)

    def slopes(self, x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
        """(n, m) ∂/∂x of values (1/m)."""
        return self._interp(x, y, 1)

    def curvatures(self, x: np.ndarray) -> np.ndarray:
        """(n, m) curvature w″ of the centreline (1/m²): the second derivative of the Hermite cubics, linear
        in each element; at a node the mean of its two elements (``beam.shape_function_matrix``)."""
        n_nodes, _, m = self.nodal.shape
        N = shape_function_matrix(self.node_x, np.atleast_1d(np.asarray(x, dtype=float)), 0.0, 2)
        return np.asarray(N @ self.nodal.reshape(n_nodes * DOFS_PER_NODE, m))

    def on_deck(self, x: np.ndarray) -> np.ndarray:
        """(n,) True where node_x[0] <= x <= node_x[-1]."""
        x = np.atleast_1d(np.asarray(x, dtype=float))
        return (x >= self.node_x[0]) & (x <= self.node_x[-1])

    def node_values(self, y: float = 0.0) -> np.ndarray:
        """(n_nodes, m) ordinates w + y·θ at the nodes."""
        return self.nodal[:, 0, :] + y * self.nodal[:, 2, :]

    def select(self, indices: Sequence[int]) -> BeamModeShapes:
        """Shapes of the given modes only."""
        idx = np.asarray(indices, dtype=int).ravel()
        return BeamModeShapes(node_x=self.node_x, nodal=self.nodal[:, :, idx], node_width=self.node_width,
                              support_x=self.support_x)


@dataclass(frozen=True, eq=False)
class ModalBasis:
    """A set of modes: omega (m,) rad/s, zeta (m,) damping ratios, dmx (m,) DMX of each mode (unity-scaled
    mode = mass-normalised / DMX), shapes (unity-scaled), kind (m,) labels 'bending' | 'torsion' | '…'."""

    omega: np.ndarray
    zeta: np.ndarray
    dmx: np.ndarray
    shapes: ModeShapes
    kind: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ('omega', 'zeta', 'dmx'):
            object.__setattr__(self, name, np.atleast_1d(np.asarray(getattr(self, name), dtype=float)))
        m = self.omega.size
        if self.zeta.size != m or self.dmx.size != m:
            raise ValueError(f'ModalBasis: omega, zeta and dmx need the same length, got {m}, '
                             f'{self.zeta.size}, {self.dmx.size}')
        if not self.kind:
            object.__setattr__(self, 'kind', ('unknown',) * m)
        elif len(self.kind) != m:
            raise ValueError(f'ModalBasis.kind needs {m} labels, got {len(self.kind)}')
        else:
            object.__setattr__(self, 'kind', tuple(self.kind))

    @property
    def n_modes(self) -> int:
        """Number of modes."""
        return int(self.omega.size)

    @property
    def modal_mass(self) -> np.ndarray:
        """(m,) kg, modal mass of the unity-scaled modes = 1/DMX²."""
        return 1.0 / self.dmx**2

    @property
    def frequencies_hz(self) -> np.ndarray:
        """(m,) natural frequencies, Hz."""
        return self.omega / (2.0 * np.pi)

    def select(self, indices: Sequence[int]) -> ModalBasis:
        """A new basis with only the given modes (in the given order)."""
        idx = np.asarray(indices, dtype=int).ravel()
        if idx.size and (idx.min() < -self.n_modes or idx.max() >= self.n_modes):
            raise IndexError(f'mode indices must lie in [0, {self.n_modes - 1}], got {idx.tolist()}')
        return ModalBasis(omega=self.omega[idx], zeta=self.zeta[idx], dmx=self.dmx[idx],
                          shapes=self.shapes.select(idx), kind=tuple(self.kind[i] for i in idx))


# ---------------------------------------------------------------------------------------------------
# damping

def rayleigh_coefficients(omega_i, omega_j=None, zeta_i=None, zeta_j=None) -> tuple[float, float]:
    """(α, β) of C = αM + βK giving ratios ζ_i, ζ_j at ω_i ≠ ω_j (rad/s): ζ(ω) = α/(2ω) + βω/2.

    Call as ``rayleigh_coefficients(omega_i, omega_j, zeta_i, zeta_j)`` or, as in ARCHITECTURE.md,
    ``rayleigh_coefficients((omega_i, omega_j), (zeta_i, zeta_j))``. α in 1/s, β in s."""
    if zeta_i is None and zeta_j is None and np.ndim(omega_i) == 1 and np.ndim(omega_j) == 1:
        (omega_i, omega_j), (zeta_i, zeta_j) = omega_i, omega_j
    wi, wj = float(omega_i), float(omega_j)
    if not (wi > 0 and wj > 0) or np.isclose(wi, wj, rtol=1e-12, atol=0):
        raise FieldError('damping.modes', f'Rayleigh damping needs two modes of distinct positive frequencies, '
                         f'got ω = {wi!r}, {wj!r} rad/s')
    A = np.array([[1.0 / (2.0 * wi), wi / 2.0], [1.0 / (2.0 * wj), wj / 2.0]])
    alpha, beta = np.linalg.solve(A, [float(zeta_i), float(zeta_j)])
    return float(alpha), float(beta)


@dataclass(frozen=True)
class Damping:
    """Damping specification for modal_analysis.

    kind 'none'; 'rayleigh' with ``modes`` = two 0-based mode indices and ``ratios`` = their ζ (counted
    among modes of ``mode_kind`` only, if given, e.g. 'bending'); 'rayleigh_ab' with ``alpha`` (1/s),
    ``beta`` (s); 'modal' with ``ratios`` one per mode (or a single value for all).
    """

    kind: str = 'none'
    ratios: tuple[float, ...] = ()
    modes: tuple[int, int] = (0, 1)
    alpha: float = 0.0
    beta: float = 0.0
    mode_kind: str | None = None

    @classmethod
    def none(cls) -> Damping:
        """Undamped."""
        return cls('none')

    @classmethod
    def rayleigh(cls, zeta_i: float, zeta_j: float, modes: tuple[int, int] = (0, 1),
                 mode_kind: str | None = None) -> Damping:
        """Rayleigh damping fitted to ratios ζ_i, ζ_j on modes (i, j) (0-based)."""
        return cls('rayleigh', ratios=(float(zeta_i), float(zeta_j)), modes=(int(modes[0]), int(modes[1])),
                   mode_kind=mode_kind)

    @classmethod
    def rayleigh_ab(cls, alpha: float, beta: float) -> Damping:
        """Rayleigh damping from its coefficients α (1/s), β (s)."""
        return cls('rayleigh_ab', alpha=float(alpha), beta=float(beta))

    @classmethod
    def modal(cls, ratios: Sequence[float] | float) -> Damping:
        """Per-mode ratios (one per mode, or one value for all)."""
        return cls('modal', ratios=tuple(float(r) for r in np.atleast_1d(ratios)))

    def zeta(self, omega: np.ndarray, kind: Sequence[str] = ()) -> np.ndarray:
        """(m,) damping ratios for modes with circular frequencies omega (rad/s)."""
        omega = np.asarray(omega, dtype=float)
        m = omega.size
        if self.kind == 'none':
            return np.zeros(m)
        if self.kind == 'modal':
            r = np.asarray(self.ratios, dtype=float)
            if r.size == 1:
                r = np.full(m, r[0])
            if r.size != m:
                raise FieldError('damping.ratios', f'needs 1 or {m} values (one per mode), got {r.size}')
            _check_ratios(r, 'damping.ratios')
            return r
        if self.kind == 'rayleigh':
            _check_ratios(np.asarray(self.ratios), 'damping.ratios')
            if len(self.ratios) != 2:
                raise FieldError('damping.ratios', 'Rayleigh damping needs exactly two ratios')
            pool = np.arange(m)
            if self.mode_kind is not None:
                pool = np.array([i for i in range(m) if kind[i] == self.mode_kind], dtype=int)
            i, j = self.modes
            if not (0 <= i < pool.size and 0 <= j < pool.size) or i == j:
                raise FieldError('damping.modes', f'two distinct indices in [0, {pool.size - 1}] needed, '
                                 f'got {self.modes}')
            alpha, beta = rayleigh_coefficients(omega[pool[i]], omega[pool[j]], *self.ratios)
        elif self.kind == 'rayleigh_ab':
            alpha, beta = self.alpha, self.beta
            if alpha < 0 or beta < 0:
                raise FieldError('damping.alpha' if alpha < 0 else 'damping.beta',
                                 f'must be >= 0, got alpha = {alpha}, beta = {beta}')
        else:
            raise FieldError('damping.kind', "must be 'none', 'modal', 'rayleigh' or 'rayleigh_ab', "
                             f'got {self.kind!r}')
        return alpha / (2.0 * omega) + beta * omega / 2.0


def _check_ratios(r: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(r)) or np.any(r < 0) or np.any(r >= 1):
        raise FieldError(name, f'damping ratios must lie in [0, 1), got {np.asarray(r).tolist()}')


def damping_ratios(damping: Damping | float | Sequence[float] | None, omega: np.ndarray,
                   kind: Sequence[str] = ()) -> np.ndarray:
    """(m,) damping ratios from any accepted damping input (None, float, per-mode list, Damping)."""
    return _as_damping(damping).zeta(np.asarray(omega, dtype=float), kind)


def _as_damping(damping) -> Damping:
    if damping is None:
        return Damping.none()
    if isinstance(damping, Damping):
        return damping
    if isinstance(damping, (int, float, np.floating)):
        return Damping.modal([float(damping)])
    return Damping.modal(damping)


# ---------------------------------------------------------------------------------------------------

def deck_grid_dmx(nodal: np.ndarray, node_width: np.ndarray | float) -> np.ndarray:
    """(m,) largest |vertical ordinate| over the deck grid: w and w ± (b/2)·θ at every node.

    Nodes only, as an FE package reports DMX (ANSYS: the largest nodal displacement of the mode): the same
    definition for built-in and imported modes, so an exported model round-trips exactly. A crest between
    nodes is not sampled, so modal masses 1/DMX² of high modes on coarse meshes exceed the continuum value.

    nodal: (n_nodes, 3, m) [w, w', θ]; node_width: (n_nodes,) or scalar deck width b (m)."""
    w = nodal[:, 0, :]
    th = nodal[:, 2, :]
    hb = 0.5 * np.broadcast_to(np.asarray(node_width, dtype=float), (nodal.shape[0],))[:, None]
    return np.max(np.abs(np.stack([w, w + hb * th, w - hb * th])), axis=(0, 1))


# not a 'round' sine value (0.5 = sin 30° sits exactly on nodes), so ties cannot flip the sign
_SIGN_LEVEL = 0.55


def first_large_sign(ordinates: np.ndarray) -> np.ndarray:
    """(m,) sign of the first row of ordinates (n_points, m) with |.| >= 0.55·max|.| of its mode."""
    big = np.abs(ordinates) >= _SIGN_LEVEL * np.abs(ordinates).max(axis=0)
    k = np.argmax(big, axis=0)
    return np.sign(ordinates[k, np.arange(ordinates.shape[1])])


def sign_convention(nodal: np.ndarray, node_width: np.ndarray) -> np.ndarray:
    """(m,) sign making the first deck-grid ordinate with |.| >= 0.55·max positive.

    Grid order: node by node along x, at each node right edge, centreline, left edge (y ascending).
    Robust to the ±peak ties of symmetric and antisymmetric modes (unlike the sign of the largest
    ordinate)."""
    w = nodal[:, 0, :]
    th = nodal[:, 2, :]
    hb = 0.5 * np.asarray(node_width, dtype=float)[:, None]
    grid = np.stack([w - hb * th, w, w + hb * th], axis=1).reshape(-1, w.shape[1])
    return first_large_sign(grid)


#: Lowest ω² (relative to the median K_ii / M_ii) at or below which the beam is taken as a mechanism: ε, so
#: that ω² is zero within the round-off of the eigen-solution (a free beam's rigid-body modes come out at
#: 0 or below). A simply supported beam of 4000 elements per span is still 4× above it; one on springs of
#: 1e-12 N/m computes ω² ≤ 0 (measured)
MECHANISM_RTOL = float(np.finfo(float).eps)


def _lowest_eigenvalue_estimate(beam: BeamModel) -> float:
    """Rayleigh quotient of the static deflection under a uniform vertical load (≥ ω₁², within a few %)."""
    e = np.zeros(beam.n_dof)
    w = beam.dof_map[:, 0]
    e[w[w >= 0]] = 1.0
    f = beam.M @ e
    try:
        u = spla.splu(beam.K.tocsc()).solve(f)
    except RuntimeError:
        return 1.0  # singular K (a mechanism): any σ < 0 keeps K - σM definite
    lam = float(u @ (beam.K @ u)) / float(u @ (beam.M @ u))
    return lam if np.isfinite(lam) and lam > 0 else 1.0


def _canonical_degenerate(lam: np.ndarray, phi: np.ndarray, rtol: float = 1e-8) -> np.ndarray:
    """Rotate each cluster of repeated eigenvalues to a solver-independent basis.

    Within a cluster any orthogonal mix is an eigenbasis; QR with column pivoting of Φcᵀ makes mode j
    vanish at the pivot DOFs of modes 0..j-1, which for decoupled parts (e.g. twin end spans in torsion)
    localises each mode on one part. An orthogonal rotation keeps M-orthonormality."""
    start = 0
    n = lam.size
    while start < n:
        stop = start + 1
        while stop < n and abs(lam[stop] - lam[start]) <= rtol * max(abs(lam[start]), 1e-300):
            stop += 1
        if stop - start > 1:
            block = phi[:, start:stop]
            q, _, piv = sla.qr(block.T, pivoting=True)
            rotated = block @ q
            phi[:, start:stop] = rotated[:, np.argsort(piv[: stop - start], kind='stable')]
        start = stop
    return phi


def modal_analysis(beam: BeamModel, n_modes: int, damping: Damping | float | Sequence[float] | None = None,
                   *, solver: str = 'auto') -> ModalBasis:
    """The n_modes lowest modes of the beam, unity-scaled (Eq. 1, docs/paper.md), with damping ratios.

    solver: 'auto' (dense below DENSE_LIMIT DOFs), 'dense' (scipy.linalg.eigh) or 'sparse' (eigsh,
    shift-invert about σ slightly below 0).

    Round-off: the stiffness of a 4th-order operator spans (elements per span)⁴ in scale, so the relative
    error of the low frequencies grows like ~0.1·ε·n_el⁴ (measured: 2e-5 at 1200, 2e-3 at 3300 elements
    per span). A warning is logged above ROUNDOFF_WARN; reach 10⁴+ DOFs with more spans, not finer ones.
    """
    n_el = np.diff(np.searchsorted(beam.node_x, beam.span_ends)).max()
    if 0.1 * np.finfo(float).eps * float(n_el) ** 4 > ROUNDOFF_WARN:
        warnings.warn(f'{n_el} elements per span: expect a round-off error of about '
                      f"{0.1 * np.finfo(float).eps * float(n_el) ** 4:.0e} in the lowest frequencies "
                      '(fewer elements per span, or more spans, for 10⁴+ DOFs)', RuntimeWarning, stacklevel=2)
    n = beam.n_dof
    if isinstance(n_modes, bool) or int(n_modes) != n_modes or not (1 <= n_modes <= n - 1):
        raise FieldError('n_modes', f'must be an integer in [1, {n - 1}] for this beam, got {n_modes!r}')
    n_modes = int(n_modes)
    if solver not in ('auto', 'dense', 'sparse'):
        raise FieldError('solver', f"must be 'auto', 'dense' or 'sparse', got {solver!r}")
    use_dense = solver == 'dense' or (solver == 'auto' and n <= DENSE_LIMIT)
    # σ below the lowest eigenvalue keeps K - σM positive definite; the modes nearest σ are the lowest.
    # Both paths solve the inverted problem M φ = μ (K - σM) φ, μ = 1/(ω² - σ): its largest μ carry the
    # lowest modes with full relative accuracy (the direct K φ = ω² M φ loses ~1e-6 on ω₁ for fine meshes).
    sigma = -1e-2 * _lowest_eigenvalue_estimate(beam)
    if use_dense:
        shifted = (beam.K - sigma * beam.M).toarray()
        mu, phi = sla.eigh(beam.M.toarray(), shifted, subset_by_index=[n - n_modes, n - 1])
        lam = sigma + 1.0 / mu
    else:
        lam, phi = spla.eigsh(beam.K.tocsc(), k=n_modes, M=beam.M.tocsc(), sigma=sigma, which='LM')
    order = np.argsort(lam)
    lam, phi = lam[order], phi[:, order]
    # a (nearly) free beam: its rigid-body modes come out at ω² of the order of round-off (or below 0),
    # whether or not the solver's factorisation noticed the singular stiffness (it depends on the LAPACK)
    k_diag, m_diag = beam.K.diagonal(), beam.M.diagonal()
    scale = float(np.median(k_diag[m_diag > 0] / m_diag[m_diag > 0]))
    if lam[0] <= MECHANISM_RTOL * scale:
        raise np.linalg.LinAlgError(f'the beam is (nearly) a mechanism: its lowest ω² = {lam[0]:.3g} rad²/s² is '
                                    f'round-off against the stiffness scale {scale:.3g} rad²/s²')
    phi = _canonical_degenerate(lam, phi)
    omega = np.sqrt(lam)
    # mass-normalise (φᵀMφ = 1)
    mm = np.einsum('ij,ij->j', phi, beam.M @ phi)
    phi = phi / np.sqrt(mm)[None, :]
    nodal = beam.expand(phi)  # (n_nodes, 3, m)
    dmx = deck_grid_dmx(nodal, beam.node_width)
    sign = sign_convention(nodal, beam.node_width)
    unity = nodal * (sign / dmx)[None, None, :]
    # kinetic-energy share in the torsion DOFs
    th_dofs = beam.dof_map[:, 2]
    th_dofs = th_dofs[th_dofs >= 0]
    if th_dofs.size:
        Mphi = beam.M @ phi
        share_t = np.einsum('ij,ij->j', phi[th_dofs], Mphi[th_dofs])
    else:
        share_t = np.zeros(n_modes)
    kind = tuple('torsion' if s > 0.5 else 'bending' for s in share_t)
    zeta = _as_damping(damping).zeta(omega, kind)
    assert unity.shape[1] == DOFS_PER_NODE
    shapes = BeamModeShapes(beam.node_x, unity, node_width=beam.node_width, support_x=beam.span_ends)
    return ModalBasis(omega=omega, zeta=zeta, dmx=dmx, shapes=shapes, kind=kind)
