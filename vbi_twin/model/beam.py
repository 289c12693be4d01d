"""Euler–Bernoulli + St Venant torsion finite-element beam (Hermite cubics, consistent mass).

Each node carries three DOFs, in this order: ``[w, w', θ]``

- ``w``  vertical displacement, m, positive upward (z up, REP 103);
- ``w'`` = dw/dx, rad (bending rotation);
- ``θ``  twist about +x, rad (right hand), so the deck point at lateral offset y moves ``w + y·θ``.

Bending uses 2-node Hermite cubic elements with the consistent mass matrix; torsion uses 2-node linear
elements (stiffness G·J/L, consistent polar mass ρ·I_polar). Spans meet at nodes; supports sit at span
ends. Every support is a fork for torsion (θ = 0).

Refinements of the ARCHITECTURE.md contract (names kept):

- ``build_beam(spans, elements_per_span, sections, supports, point_masses=(), *, added_mass=0.0,
  e_scale=1.0, torsion=True)``; ``elements_per_span`` and ``sections`` may be a single value or one per
  span; ``supports`` may hold :class:`Support` objects or plain kind strings (one per span end, in order).
- ``Section.I_polar`` defaults to ``I + A·b²/12`` (mass spread uniformly over the deck width b), so the
  polar mass per length is ``rho·I_polar`` (kg·m²/m); ``Section.from_poisson`` builds G from ν.
- :class:`BeamModel` also carries ``full_node_dofs`` helpers, ``span_ends`` and ``node_width``.
- ``static_influence_lines`` lives in :mod:`vbi_twin.model.influence` (it interpolates like the mode shapes).
- Bad input raises :class:`vbi_twin.errors.FieldError` (a ``ValueError``) whose ``.field`` names the input field.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from math import isfinite

import numpy as np
import scipy.sparse as sp

from ..errors import FieldError
from .point_mass import PointMass

__all__ = [
    'BeamModel',
    'PointMass',
    'Section',
    'Support',
    'SUPPORT_KINDS',
    'build_beam',
    'shape_function_matrix',
    'shear_modulus',
]

SUPPORT_KINDS = ('pinned', 'roller', 'clamped', 'rotational_spring', 'vertical_spring')
DOFS_PER_NODE = 3
_W, _WP, _TH = 0, 1, 2


def _positive(field_name: str, value: float, unit: str) -> None:
    if not isinstance(value, (int, float, np.floating, np.integer)) or not isfinite(value) or value <= 0:
        raise FieldError(field_name, f'must be a finite number > 0 ({unit}), got {value!r}')


def _non_negative(field_name: str, value: float, unit: str) -> None:
    if not isinstance(value, (int, float, np.floating, np.integer)) or not isfinite(value) or value < 0:
        raise FieldError(field_name, f'must be a finite number >= 0 ({unit}), got {value!r}')


def shear_modulus(E: float, nu: float) -> float:
    """Shear modulus G = E / (2 (1 + ν)), Pa, for Poisson's ratio ν in (-1, 0.5]."""
    _positive('E', E, 'Pa')
    if not (isfinite(nu) and -1.0 < nu <= 0.5):
        raise FieldError('nu', f"Poisson's ratio must lie in (-1, 0.5], got {nu!r}")
    return E / (2.0 * (1.0 + nu))


@dataclass(frozen=True)
class Section:
    """Cross-section of one span.

    E, G: Young's and shear moduli (Pa); A: area (m²); I: second moment about the horizontal axis (m⁴);
    J: St Venant torsion constant (m⁴); rho: density (kg/m³); width: deck width b (m);
    I_polar: polar second moment for the rotary mass (m⁴), polar mass per length = rho·I_polar
    (kg·m²/m). Default ``I + A·width²/12``.
    """

    E: float
    G: float
    A: float
    I: float
    J: float
    rho: float
    width: float
    I_polar: float | None = None

    def __post_init__(self) -> None:
        _positive('E', self.E, 'Pa')
        _positive('G', self.G, 'Pa')
        _positive('A', self.A, 'm²')
        _positive('I', self.I, 'm⁴')
        _positive('J', self.J, 'm⁴')
        _positive('rho', self.rho, 'kg/m³')
        _positive('width', self.width, 'm')
        if self.I_polar is not None:
            _positive('I_polar', self.I_polar, 'm⁴')

    @classmethod
    def from_poisson(
        cls, E: float, nu: float, A: float, I: float, J: float, rho: float, width: float,
        I_polar: float | None = None,
    ) -> Section:
        """Section with G = E/(2(1+ν))."""
        return cls(E=E, G=shear_modulus(E, nu), A=A, I=I, J=J, rho=rho, width=width, I_polar=I_polar)

    @property
    def polar_moment(self) -> float:
        """I_polar actually used, m⁴."""
        return self.I_polar if self.I_polar is not None else self.I + self.A * self.width**2 / 12.0

    @property
    def mass_per_length(self) -> float:
        """rho·A, kg/m."""
        return self.rho * self.A


@dataclass(frozen=True)
class Support:
    """A support at a span end x (m).

    kind: 'pinned' | 'roller' (w = 0), 'clamped' (w = w' = 0), 'rotational_spring' (w = 0, spring k_rot
    N·m/rad on w'), 'vertical_spring' (spring k_vert N/m on w). All kinds restrain θ (fork support).
    """

    x: float
    kind: str
    k_rot: float = 0.0
    k_vert: float = 0.0


@dataclass(frozen=True, eq=False)
class BeamModel:
    """Assembled beam. K (N/m…), M (kg…) are reduced (constrained DOFs removed), CSR, symmetric.

    node_x: (n_nodes,) m, from 0 to length; dof_map: (n_nodes, 3) reduced DOF index of [w, w', θ] or -1
    where constrained; width: largest deck width (m); node_width: (n_nodes,) deck width at each node (m);
    span_ends: (n_spans+1,) m.
    """

    node_x: np.ndarray
    K: sp.csr_matrix
    M: sp.csr_matrix
    dof_map: np.ndarray
    width: float
    length: float
    node_width: np.ndarray = field(repr=False)
    span_ends: np.ndarray = field(repr=False)
    spans: tuple[float, ...] = ()
    elements_per_span: tuple[int, ...] = ()
    sections: tuple[Section, ...] = ()
    supports: tuple[Support, ...] = ()
    torsion: bool = True

    @property
    def n_dof(self) -> int:
        """Number of free (reduced) DOFs."""
        return int(self.K.shape[0])

    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return int(self.node_x.size)

    def expand(self, reduced: np.ndarray) -> np.ndarray:
        """Reduced DOF vectors (n_dof, ...) → nodal array (n_nodes, 3, ...) with zeros where constrained."""
        reduced = np.asarray(reduced)
        full = np.zeros((self.n_nodes * DOFS_PER_NODE,) + reduced.shape[1:], dtype=reduced.dtype)
        flat = self.dof_map.ravel()
        free = flat >= 0
        full[free] = reduced[flat[free]]
        return full.reshape((self.n_nodes, DOFS_PER_NODE) + reduced.shape[1:])


# ---------------------------------------------------------------------------------------------------
# element matrices (vectorised over elements); local DOF order [w1, w1', θ1, w2, w2', θ2]

def _element_stiffness(L: np.ndarray, EI: np.ndarray, GJ: np.ndarray) -> np.ndarray:
    """(n_el, 6, 6) element stiffness: Hermite bending + linear St Venant torsion."""
    n = L.size
    k = np.zeros((n, 6, 6))
    b = EI / L**3
    bend = np.array([[12.0, 6.0, -12.0, 6.0], [6.0, 4.0, -6.0, 2.0], [-12.0, -6.0, 12.0, -6.0],
                     [6.0, 2.0, -6.0, 4.0]])
    powers = np.array([[0, 1, 0, 1], [1, 2, 1, 2], [0, 1, 0, 1], [1, 2, 1, 2]])
    kb = b[:, None, None] * bend[None] * L[:, None, None] ** powers[None]
    idx = np.array([0, 1, 3, 4])
    k[:, idx[:, None], idx[None, :]] = kb
    t = GJ / L
    k[:, 2, 2] = t
    k[:, 5, 5] = t
    k[:, 2, 5] = -t
    k[:, 5, 2] = -t
    return k


def _element_mass(L: np.ndarray, m: np.ndarray, mp: np.ndarray) -> np.ndarray:
    """(n_el, 6, 6) consistent mass: m = mass per length (kg/m), mp = polar mass per length (kg·m)."""
    n = L.size
    me = np.zeros((n, 6, 6))
    c = m * L / 420.0
    bend = np.array([[156.0, 22.0, 54.0, -13.0], [22.0, 4.0, 13.0, -3.0], [54.0, 13.0, 156.0, -22.0],
                     [-13.0, -3.0, -22.0, 4.0]])
    powers = np.array([[0, 1, 0, 1], [1, 2, 1, 2], [0, 1, 0, 1], [1, 2, 1, 2]])
    mb = c[:, None, None] * bend[None] * L[:, None, None] ** powers[None]
    idx = np.array([0, 1, 3, 4])
    me[:, idx[:, None], idx[None, :]] = mb
    t = mp * L / 6.0
    me[:, 2, 2] = 2.0 * t
    me[:, 5, 5] = 2.0 * t
    me[:, 2, 5] = t
    me[:, 5, 2] = t
    return me


def _local_shapes(node_x: np.ndarray, x: np.ndarray, y: np.ndarray, derivative: int, side: str = 'right'
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Element index (n,), local shape values (n, 6) and on-deck mask (n,) at points (x, y).

    Row k multiplies [w1, w1', θ1, w2, w2', θ2] of the element holding x; the vertical ordinate is
    w + y·θ (derivative=0), its x-derivative (derivative=1) or the curvature w″ of the centreline
    (derivative=2: θ is linear, so the twist adds none). A point on a node belongs to the element on its
    right (``side='right'``) or on its left (``'left'``). Off-deck rows are zero.
    """
    n_el = node_x.size - 1
    on = (x >= node_x[0]) & (x <= node_x[-1])
    e = np.clip(np.searchsorted(node_x, x, side=side) - 1, 0, n_el - 1)
    x0 = node_x[e]
    L = node_x[e + 1] - x0
    s = np.where(on, (x - x0) / L, 0.0)
    s2 = s * s
    s3 = s2 * s
    N = np.empty((x.size, 6))
    if derivative == 0:
        N[:, 0] = 1.0 - 3.0 * s2 + 2.0 * s3
        N[:, 1] = L * (s - 2.0 * s2 + s3)
        N[:, 2] = y * (1.0 - s)
        N[:, 3] = 3.0 * s2 - 2.0 * s3
        N[:, 4] = L * (s3 - s2)
        N[:, 5] = y * s
    elif derivative == 1:
        N[:, 0] = (6.0 * s2 - 6.0 * s) / L
        N[:, 1] = 1.0 - 4.0 * s + 3.0 * s2
        N[:, 2] = -y / L
        N[:, 3] = (6.0 * s - 6.0 * s2) / L
        N[:, 4] = 3.0 * s2 - 2.0 * s
        N[:, 5] = y / L
    elif derivative == 2:
        N[:, 0] = (12.0 * s - 6.0) / L**2
        N[:, 1] = (6.0 * s - 4.0) / L
        N[:, 2] = 0.0
        N[:, 3] = (6.0 - 12.0 * s) / L**2
        N[:, 4] = (6.0 * s - 2.0) / L
        N[:, 5] = 0.0
    else:
        raise ValueError(f'derivative must be 0, 1 or 2, got {derivative!r}')
    N[~on] = 0.0
    return e, N, on


#: a point within NODE_SNAP × the element length of a node is on it (the curvature there is the mean of both sides)
NODE_SNAP = 1e-9


def snap_to_nodes(node_x: np.ndarray, x: np.ndarray) -> np.ndarray:
    """x with every point within NODE_SNAP element lengths of a node moved onto it (m)."""
    x = np.array(x, dtype=float)
    k = np.clip(np.searchsorted(node_x, x), 1, node_x.size - 1)
    nearest = np.where(np.abs(x - node_x[k - 1]) <= np.abs(node_x[k] - x), k - 1, k)
    h = np.diff(node_x)[np.clip(nearest, 0, node_x.size - 2)]
    close = np.abs(x - node_x[nearest]) <= NODE_SNAP * h
    x[close] = node_x[nearest[close]]
    return x


def shape_function_matrix(
    node_x: np.ndarray, x: np.ndarray, y: np.ndarray | float = 0.0, derivative: int = 0,
    dof_map: np.ndarray | None = None,
) -> sp.csr_matrix:
    """Sparse (n_points, n_cols) interpolation matrix of the vertical ordinate w + y·θ at (x, y).

    With ``dof_map=None`` the columns are the full nodal DOFs (3·n_nodes, order [w, w', θ] per node);
    with a ``dof_map`` (n_nodes, 3) the columns are the reduced DOFs (constrained entries dropped).
    ``derivative=1`` gives ∂/∂x (1/m). Points with x outside [node_x[0], node_x[-1]] give zero rows.
    x of any shape is flattened (row order = x.ravel()); y broadcasts against x.
    ``derivative=2`` gives the curvature w″ of the centreline (1/m²), piecewise linear and discontinuous at
    the nodes: a point within ``NODE_SNAP`` of an interior node takes the mean of its two elements' values
    (where a point load sits, both are the exact curvature of the FE solution).
    """
    node_x = np.asarray(node_x, dtype=float)
    x_in = np.atleast_1d(np.asarray(x, dtype=float))
    y = np.broadcast_to(np.asarray(y, dtype=float), x_in.shape).ravel()
    x = x_in.ravel()
    if derivative != 2:
        return _shape_matrix(node_x, x, y, derivative, dof_map, 'right')
    x = snap_to_nodes(node_x, x)
    return ((_shape_matrix(node_x, x, y, 2, dof_map, 'right') + _shape_matrix(node_x, x, y, 2, dof_map, 'left'))
            * 0.5).tocsr()


def _shape_matrix(node_x: np.ndarray, x: np.ndarray, y: np.ndarray, derivative: int, dof_map: np.ndarray | None,
                  side: str) -> sp.csr_matrix:
    """:func:`shape_function_matrix` with a node's point on the element of ``side``."""
    e, N, _ = _local_shapes(node_x, x, y, derivative, side)
    base = DOFS_PER_NODE * e
    cols = base[:, None] + np.array([0, 1, 2, 3, 4, 5])[None, :]
    n_full = DOFS_PER_NODE * node_x.size
    if dof_map is not None:
        red = np.asarray(dof_map).ravel()[cols]
        keep = red >= 0
        N = np.where(keep, N, 0.0)
        cols = np.where(keep, red, 0)
        n_cols = int(np.asarray(dof_map).max()) + 1
    else:
        n_cols = n_full
    indptr = np.arange(0, 6 * x.size + 1, 6)
    return sp.csr_matrix((N.ravel(), cols.ravel(), indptr), shape=(x.size, n_cols))


# ---------------------------------------------------------------------------------------------------

def _per_span(value, n_spans: int, name: str) -> list:
    if isinstance(value, (list, tuple, np.ndarray)):
        if len(value) != n_spans:
            raise FieldError(name, f'needs one entry per span ({n_spans}), got {len(value)}')
        return list(value)
    return [value] * n_spans


def _coerce_support(item, x_end: float, i: int, tol: float) -> Support:
    name = f'supports[{i}]'
    if isinstance(item, str):
        item = Support(x=x_end, kind=item)
    elif isinstance(item, dict):
        item = Support(**{'x': x_end, **item})
    if not isinstance(item, Support):
        raise FieldError(name, f'must be a Support or a kind string, got {type(item).__name__}')
    if item.kind not in SUPPORT_KINDS:
        raise FieldError(f'{name}.kind', f'must be one of {", ".join(SUPPORT_KINDS)}; got {item.kind!r}')
    if not isfinite(item.x) or abs(item.x - x_end) > tol:
        raise FieldError(f'{name}.x', f'must be the span end x = {x_end:g} m, got {item.x!r}')
    if item.kind == 'rotational_spring':
        _non_negative(f'{name}.k_rot', item.k_rot, 'N·m/rad')
    if item.kind == 'vertical_spring':
        _positive(f'{name}.k_vert', item.k_vert, 'N/m')
    return item


def build_beam(
    spans: Sequence[float],
    elements_per_span: int | Sequence[int],
    sections: Section | Sequence[Section],
    supports: Sequence[Support | str],
    point_masses: Sequence[PointMass | tuple] = (),
    *,
    added_mass: float | Sequence[float] = 0.0,
    e_scale: float = 1.0,
    torsion: bool = True,
) -> BeamModel:
    """Assemble a multi-span beam.

    spans: span lengths (m, > 0); elements_per_span: int >= 1, or one per span; sections: a Section or one
    per span; supports: one per span end (n_spans + 1), in x order; point_masses: PointMass(x, mass, y)
    or (x, mass[, y]) tuples (consistent, through the shape functions); added_mass: non-structural mass
    per length (kg/m, spread uniformly over the deck width, so it adds polar mass m·b²/12), scalar or
    per span; e_scale: multiplier on every E (calibration); torsion=False constrains every θ (a plane
    beam). Returns the reduced sparse K and M.
    """
    spans_list = list(np.atleast_1d(np.asarray(spans, dtype=float))) if not isinstance(spans, str) else []
    if len(spans_list) == 0:
        raise FieldError('spans', 'needs at least one span length (m)')
    for i, s in enumerate(spans_list):
        _positive(f'spans[{i}]', s, 'm')
    n_spans = len(spans_list)
    eps = _per_span(elements_per_span, n_spans, 'elements_per_span')
    for i, n in enumerate(eps):
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise FieldError(f'elements_per_span[{i}]', f'must be an integer >= 1, got {n!r}')
    eps = [int(n) for n in eps]
    secs = _per_span(sections, n_spans, 'sections')
    for i, s in enumerate(secs):
        if not isinstance(s, Section):
            raise FieldError(f'sections[{i}]', f'must be a Section, got {type(s).__name__}')
    added = _per_span(added_mass, n_spans, 'added_mass')
    for i, a in enumerate(added):
        _non_negative(f'added_mass[{i}]' if n_spans > 1 else 'added_mass', a, 'kg/m')
    _positive('e_scale', e_scale, '-')

    span_ends = np.concatenate([[0.0], np.cumsum(spans_list)])
    length = float(span_ends[-1])
    tol = 1e-9 * max(length, 1.0)
    if len(supports) != n_spans + 1:
        raise FieldError('supports', f'needs one support per span end: {n_spans + 1} for {n_spans} '
                                         f'span(s), got {len(supports)}')
    sups = tuple(_coerce_support(s, float(span_ends[i]), i, max(tol, 1e-6)) for i, s in enumerate(supports))

    # nodes and elements
    pieces = [np.linspace(span_ends[i], span_ends[i + 1], eps[i] + 1)[:-1] for i in range(n_spans)]
    node_x = np.concatenate(pieces + [[length]])
    span_of_el = np.repeat(np.arange(n_spans), eps)
    L = np.diff(node_x)
    EI = np.array([secs[i].E * secs[i].I * e_scale for i in range(n_spans)])[span_of_el]
    GJ = np.array([secs[i].G * secs[i].J * e_scale for i in range(n_spans)])[span_of_el]
    width_span = np.array([s.width for s in secs])
    m_len = np.array([secs[i].mass_per_length + added[i] for i in range(n_spans)])[span_of_el]
    mp_len = np.array([secs[i].rho * secs[i].polar_moment + added[i] * secs[i].width**2 / 12.0
                       for i in range(n_spans)])[span_of_el]

    n_nodes = node_x.size
    n_full = DOFS_PER_NODE * n_nodes
    ke = _element_stiffness(L, EI, GJ)
    me = _element_mass(L, m_len, mp_len)
    el_dofs = DOFS_PER_NODE * np.arange(n_nodes - 1)[:, None] + np.arange(6)[None, :]
    rows = np.broadcast_to(el_dofs[:, :, None], ke.shape).ravel()
    cols = np.broadcast_to(el_dofs[:, None, :], ke.shape).ravel()

    # supports: springs and constraints
    node_of_support = np.searchsorted(node_x, span_ends - tol)
    constrained = np.zeros(n_full, dtype=bool)
    spring_idx: list[int] = []
    spring_val: list[float] = []
    for s, nd in zip(sups, node_of_support, strict=True):
        d = DOFS_PER_NODE * int(nd)
        constrained[d + _TH] = True
        if s.kind in ('pinned', 'roller', 'rotational_spring'):
            constrained[d + _W] = True
        elif s.kind == 'clamped':
            constrained[d + _W] = constrained[d + _WP] = True
        if s.kind == 'rotational_spring' and s.k_rot > 0:
            spring_idx.append(d + _WP)
            spring_val.append(float(s.k_rot))
        if s.kind == 'vertical_spring':
            spring_idx.append(d + _W)
            spring_val.append(float(s.k_vert))
    if not torsion:
        constrained[_TH::DOFS_PER_NODE] = True

    K_full = sp.coo_matrix(
        (np.concatenate([ke.ravel(), spring_val]), (np.concatenate([rows, spring_idx]).astype(np.int64),
                                                    np.concatenate([cols, spring_idx]).astype(np.int64))),
        shape=(n_full, n_full)).tocsr()
    M_full = sp.coo_matrix((me.ravel(), (rows, cols)), shape=(n_full, n_full)).tocsr()

    # point masses, consistent: M += m n nᵀ with n the ordinate shape vector at (x, y)
    pm_rows = []
    for j, p in enumerate(point_masses):
        if not isinstance(p, PointMass):
            try:
                p = PointMass(*p)
            except TypeError as exc:
                raise FieldError(f'point_masses[{j}]', 'must be PointMass(x, mass, y) or (x, mass[, y])'
                                     ) from exc
        if not isfinite(p.x) or not (0.0 <= p.x <= length):
            raise FieldError(f'point_masses[{j}].x',
                                 f'must lie on the deck [0, {length:g}] m, got {p.x!r}')
        _positive(f'point_masses[{j}].mass', p.mass, 'kg')
        if not isfinite(p.y):
            raise FieldError(f'point_masses[{j}].y', f'must be finite (m), got {p.y!r}')
        pm_rows.append((p, shape_function_matrix(node_x, [p.x], p.y)))
    for p, n in pm_rows:
        M_full = M_full + p.mass * (n.T @ n)

    free = np.flatnonzero(~constrained)
    dof_map = -np.ones(n_full, dtype=np.int64)
    dof_map[free] = np.arange(free.size)
    K = K_full[free][:, free].tocsr()
    M = sp.csr_matrix(M_full)[free][:, free].tocsr()
    K = ((K + K.T) * 0.5).tocsr()
    M = ((M + M.T) * 0.5).tocsr()

    node_width = np.zeros(n_nodes)
    el_w = width_span[span_of_el]
    node_width[:-1] = el_w
    node_width[1:] = np.maximum(node_width[1:], el_w)
    return BeamModel(
        node_x=node_x, K=K, M=M, dof_map=dof_map.reshape(n_nodes, DOFS_PER_NODE),
        width=float(width_span.max()), length=length, node_width=node_width, span_ends=span_ends,
        spans=tuple(float(s) for s in spans_list), elements_per_span=tuple(eps), sections=tuple(secs),
        supports=sups, torsion=bool(torsion),
    )
