"""Imported-modes files (modes from ANSYS, OpenSees, … or exported from the built-in beam).

Format (fully documented in docs/modes_file.md): a mapping with the keys

- ``format``: ``'vbi_twin.modes/1'``;
- ``units``: ``{length: m | mm, mass: kg | t, frequency: Hz}``;
- ``x``, ``y``: (n_nodes,) deck node coordinates (length unit);
- ``frequencies_hz``: (n_modes,) natural frequencies, > 0;
- ``mode_shapes``: (n_modes, n_nodes) mass-normalised vertical ordinates (1/sqrt(mass unit)), + up;
- optional ``damping_ratios`` (n_modes,), ``kind`` (n_modes labels), ``support_x`` (x of the supports:
  the spline is split there so that slopes may jump), ``description``, and ``curvature_x`` (n_c,) with
  ``curvature_shapes`` (n_modes, n_c): the mass-normalised centreline curvature ∂²w/∂x² of each mode at
  those x (the strain gauges'), used there instead of the spline's second derivative.

Stored as YAML (``.yaml``/``.yml``), JSON (``.json``) or NumPy ``.npz`` (same keys; ``units`` as
``units_length``/``units_mass``/``units_frequency`` strings, or a JSON string under ``units``).

The nodes form a deck grid: one or more lateral lines (distinct y), each holding the same set of x.
Along x each line is interpolated with a cubic spline (``scipy.interpolate.CubicSpline``,
not-a-knot, piecewise between ``support_x``); across lines linearly in y, with y clamped to
[y_min, y_max]; zero off the deck x ∉ [x_min, x_max]. The spline is held in Hermite form (values and
end slopes per element), so evaluation is one sparse product per call.

Unity scaling as for the built-in beam: DMX_r = max |mass-normalised ordinate| over the file nodes,
unity-scaled mode = φ_r/DMX_r (sign: the first node, x-major then y ascending, with |.| ≥ 0.55 is
positive), modal mass 1/DMX_r².
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import yaml
from scipy.interpolate import CubicSpline

from vbi_twin.atomic import atomic_write, atomic_write_text
from vbi_twin.bounded import checked_file, checked_npz, read_text
from vbi_twin.errors import FieldError
from vbi_twin.model.beam import snap_to_nodes
from vbi_twin.model.modes import (
    BeamModeShapes,
    Damping,
    ModalBasis,
    damping_ratios,
    first_large_sign,
)

__all__ = ['FORMAT', 'ImportedModeShapes', 'export_modes', 'load_modes', 'modes_from_mapping',
           'read_modes']

FORMAT = 'vbi_twin.modes/1'
LENGTH_UNITS = {'m': 1.0, 'mm': 1e-3}
MASS_UNITS = {'kg': 1.0, 't': 1e3}
FREQUENCY_UNITS = ('Hz',)
MAX_FREQUENCY_HZ = 1e4     # no structural mode of a bridge is higher; the step would underflow


def _file_error(key: str, message: str, path: str | Path | None = None) -> FieldError:
    """The FieldError for ``key`` of a modes file: field ``'<path>:<key>'`` (``key`` alone without a path,
    the path alone for the file as a whole, ``key`` = '')."""
    if path is None:
        return FieldError(key or 'modes', message)
    return FieldError(f'{path}:{key}' if key else str(path), message)


# ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ImportedModeShapes:
    """Unity-scaled vertical mode shapes on a deck grid of lateral lines (see module docstring).

    node_x: (n_x,) m, line_y: (n_lines,) m ascending, ordinates: (n_lines, n_x, m) unity-scaled values,
    support_x: x (m) where the spline is split (slopes may jump), including both deck ends.
    """

    node_x: np.ndarray
    line_y: np.ndarray
    ordinates: np.ndarray
    support_x: np.ndarray
    curvature_x: np.ndarray | None = None        # (n_c,) m: points whose curvature the file gives
    curvature_values: np.ndarray | None = None   # (n_c, m) unity-scaled curvature there, 1/m²
    _hermite: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        x = np.asarray(self.node_x, dtype=float)
        ords = np.asarray(self.ordinates, dtype=float)
        object.__setattr__(self, 'node_x', x)
        object.__setattr__(self, 'line_y', np.asarray(self.line_y, dtype=float))
        object.__setattr__(self, 'ordinates', ords)
        object.__setattr__(self, 'support_x', np.asarray(self.support_x, dtype=float))
        n_lines, n_x, m = ords.shape
        # Hermite data per (line, element): [v_a, s_a, v_b, s_b], slopes from the piecewise splines
        slope_a = np.empty((n_lines, n_x - 1, m))
        slope_b = np.empty((n_lines, n_x - 1, m))
        cuts = np.searchsorted(x, self.support_x)
        for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
            seg = slice(lo, hi + 1)
            spline = CubicSpline(x[seg], ords[:, seg, :], axis=1)
            d = spline(x[seg], 1)
            slope_a[:, lo:hi, :] = d[:, :-1, :]
            slope_b[:, lo:hi, :] = d[:, 1:, :]
        herm = np.stack([ords[:, :-1, :], slope_a, ords[:, 1:, :], slope_b], axis=2)  # (l, e, 4, m)
        object.__setattr__(self, '_hermite', np.ascontiguousarray(herm.reshape(-1, m)))

    @property
    def n_modes(self) -> int:
        """Number of modes."""
        return int(self.ordinates.shape[2])

    def on_deck(self, x: np.ndarray) -> np.ndarray:
        """(n,) True where node_x[0] <= x <= node_x[-1]."""
        x = np.atleast_1d(np.asarray(x, dtype=float))
        return (x >= self.node_x[0]) & (x <= self.node_x[-1])

    def _matrix(self, x: np.ndarray, y: np.ndarray | float, derivative: int, side: str = 'right') -> sp.csr_matrix:
        x_in = np.atleast_1d(np.asarray(x, dtype=float))
        y = np.broadcast_to(np.asarray(y, dtype=float), x_in.shape).ravel()
        x = x_in.ravel()
        nx = self.node_x
        n_el = nx.size - 1
        on = self.on_deck(x)
        e = np.clip(np.searchsorted(nx, x, side=side) - 1, 0, n_el - 1)
        h = nx[e + 1] - nx[e]
        s = np.where(on, (x - nx[e]) / h, 0.0)
        s2, s3 = s * s, s * s * s
        if derivative == 0:
            N = np.stack([1 - 3 * s2 + 2 * s3, h * (s - 2 * s2 + s3), 3 * s2 - 2 * s3, h * (s3 - s2)], axis=1)
        elif derivative == 1:
            N = np.stack([(6 * s2 - 6 * s) / h, 1 - 4 * s + 3 * s2, (6 * s - 6 * s2) / h, 3 * s2 - 2 * s],
                         axis=1)
        else:
            N = np.stack([(12 * s - 6) / h**2, (6 * s - 4) / h, (6 - 12 * s) / h**2, (6 * s - 2) / h], axis=1)
        N[~on] = 0.0
        ly = self.line_y
        if ly.size == 1:
            j0 = np.zeros(x.size, dtype=np.int64)
            t = np.zeros(x.size)
        else:
            yc = np.clip(y, ly[0], ly[-1])
            j0 = np.clip(np.searchsorted(ly, yc, side='right') - 1, 0, ly.size - 2)
            t = (yc - ly[j0]) / (ly[j0 + 1] - ly[j0])
        j1 = np.minimum(j0 + 1, ly.size - 1)
        cols0 = ((j0 * n_el + e) * 4)[:, None] + np.arange(4)[None, :]
        cols1 = ((j1 * n_el + e) * 4)[:, None] + np.arange(4)[None, :]
        data = np.concatenate([N * (1 - t)[:, None], N * t[:, None]], axis=1)
        cols = np.concatenate([cols0, cols1], axis=1)
        indptr = np.arange(0, 8 * x.size + 1, 8)
        return sp.csr_matrix((data.ravel(), cols.ravel(), indptr), shape=(x.size, self._hermite.shape[0]))

    def values(self, x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
        """(n, m) unity-scaled vertical ordinate at (x, y) (m); 0 off the deck."""
        return np.asarray(self._matrix(x, y, 0) @ self._hermite)

    def slopes(self, x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
        """(n, m) ∂/∂x of values (1/m); 0 off the deck."""
        return np.asarray(self._matrix(x, y, 1) @ self._hermite)

    def curvatures(self, x: np.ndarray) -> np.ndarray:
        """(n, m) curvature w″ (1/m²) on the centreline (y = 0, linear between lines): the file's
        ``curvature_shapes`` at its ``curvature_x`` (within 1e-9 of the deck length), elsewhere the splines'
        second derivative (continuous within a span; at a support the mean of both sides). 0 off the deck."""
        x = snap_to_nodes(self.node_x, np.atleast_1d(np.asarray(x, dtype=float)).ravel())
        both = self._matrix(x, 0.0, 2, 'right') + self._matrix(x, 0.0, 2, 'left')
        out = 0.5 * np.asarray(both @ self._hermite)
        if self.curvature_x is not None:
            tol = 1e-9 * max(1.0, float(self.node_x[-1] - self.node_x[0]))
            gap = np.abs(x[:, None] - self.curvature_x[None, :])
            hit = gap.min(axis=1) <= tol
            out[hit] = self.curvature_values[np.argmin(gap[hit], axis=1)]
        return out

    def node_values(self, y: float = 0.0) -> np.ndarray:
        """(n_x, m) ordinates at the node x positions on line y (linear between lines, clamped)."""
        return self.values(self.node_x, y)

    def select(self, indices: Sequence[int]) -> ImportedModeShapes:
        """Shapes of the given modes only."""
        idx = np.asarray(indices, dtype=int).ravel()
        return ImportedModeShapes(self.node_x, self.line_y, self.ordinates[:, :, idx], self.support_x,
                                  self.curvature_x,
                                  None if self.curvature_values is None else self.curvature_values[:, idx])


# ---------------------------------------------------------------------------------------------------
# reading

def _array(data: Mapping, key: str, path, ndim: int, dtype=float, required: bool = True) -> np.ndarray | None:
    if key not in data or data[key] is None:
        if required:
            raise _file_error(key, 'is required', path)
        return None
    try:
        arr = np.asarray(data[key], dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise _file_error(key, f'must be a numeric array of {ndim} dimension(s)', path) from exc
    if arr.ndim != ndim:
        raise _file_error(key, f'must have {ndim} dimension(s), got shape {arr.shape}', path)
    if dtype is float and not np.all(np.isfinite(arr)):
        raise _file_error(key, 'contains NaN or infinite values', path)
    return arr


def _units(data: Mapping, path) -> tuple[float, float]:
    units = data.get('units')
    if isinstance(units, str):
        try:
            units = json.loads(units)
        except json.JSONDecodeError as exc:
            raise _file_error('units', 'must be a mapping {length, mass, frequency}', path) from exc
    if units is None and 'units_length' in data:
        units = {k: str(data.get(f'units_{k}', '')) for k in ('length', 'mass', 'frequency')}
    if not isinstance(units, Mapping):
        raise _file_error('units', 'is required: {length: m|mm, mass: kg|t, frequency: Hz}', path)
    length, mass, freq = (str(units.get(k, '')) for k in ('length', 'mass', 'frequency'))
    if length not in LENGTH_UNITS:
        raise _file_error('units.length', f'must be one of {sorted(LENGTH_UNITS)}, got {length!r}', path)
    if mass not in MASS_UNITS:
        raise _file_error('units.mass', f'must be one of {sorted(MASS_UNITS)}, got {mass!r}', path)
    if freq not in FREQUENCY_UNITS:
        raise _file_error('units.frequency', f"must be 'Hz', got {freq!r}", path)
    return LENGTH_UNITS[length], MASS_UNITS[mass]


def modes_from_mapping(data: Mapping, path: str | Path | None = None,
                       damping: Damping | float | Sequence[float] | None = None) -> ModalBasis:
    """Validate an imported-modes mapping and build the unity-scaled ModalBasis.

    damping: if given, overrides the file's ``damping_ratios`` (any input accepted by modal_analysis)."""
    if not isinstance(data, Mapping):
        raise _file_error('', 'the file must hold a mapping of keys', path)
    fmt = data.get('format')
    if isinstance(fmt, np.ndarray):
        fmt = str(fmt)
    if fmt != FORMAT:
        raise _file_error('format', f'must be {FORMAT!r}, got {fmt!r}', path)
    to_m, to_kg = _units(data, path)
    x = _array(data, 'x', path, 1) * to_m
    y = _array(data, 'y', path, 1) * to_m
    if x.size != y.size:
        raise _file_error('y', f'needs one value per node ({x.size}), got {y.size}', path)
    freq = _array(data, 'frequencies_hz', path, 1)
    if freq.size == 0:
        raise _file_error('frequencies_hz', 'needs at least one mode', path)
    if np.any(freq <= 0):
        raise _file_error('frequencies_hz', f'must all be > 0 Hz, got min {freq.min():g}', path)
    if np.any(freq > MAX_FREQUENCY_HZ):
        raise _file_error('frequencies_hz', f'must all be ≤ {MAX_FREQUENCY_HZ:g} Hz, got max {freq.max():g}', path)
    n_modes, n_nodes = freq.size, x.size
    phi = _array(data, 'mode_shapes', path, 2)
    if phi.shape != (n_modes, n_nodes):
        raise _file_error('mode_shapes', f'must have shape (n_modes, n_nodes) = ({n_modes}, {n_nodes}), '
                                            f'got {phi.shape}', path)
    phi = phi / np.sqrt(to_kg)  # 1/sqrt(t) → 1/sqrt(kg)
    # deck grid: lines of equal y sharing the same x
    line_y = np.unique(y)
    order = np.lexsort((x, y))
    xs, ys, ph = x[order], y[order], phi[:, order]
    n_lines = line_y.size
    if n_nodes % n_lines:
        raise _file_error('x', f'the nodes must form a grid: {n_lines} lateral lines sharing the same x',
                             path)
    n_x = n_nodes // n_lines
    grid_x = xs.reshape(n_lines, n_x)
    if not np.all(ys.reshape(n_lines, n_x) == line_y[:, None]) or not np.allclose(
            grid_x, grid_x[0], rtol=0, atol=1e-9 * max(1.0, float(np.abs(x).max()))):
        raise _file_error('x', f'the nodes must form a grid: every lateral line (y = {line_y.tolist()}) '
                                  'needs the same set of x', path)
    node_x = grid_x[0]
    if n_x < 4:
        raise _file_error('x', f'each lateral line needs at least 4 nodes, got {n_x}', path)
    if np.any(np.diff(node_x) <= 0):
        k = int(np.argmax(np.diff(node_x) <= 0))
        raise _file_error('x', f'x must be strictly increasing along each line; repeated x = {node_x[k]!r}',
                             path)
    ordinates = ph.reshape(n_modes, n_lines, n_x).transpose(1, 2, 0)  # (lines, x, modes)
    # supports (spline breaks)
    sup = _array(data, 'support_x', path, 1, required=False)
    breaks = np.array([node_x[0], node_x[-1]])
    if sup is not None:
        sup = sup * to_m
        idx = np.searchsorted(node_x, sup)
        ok = (idx < n_x) & np.isclose(node_x[np.minimum(idx, n_x - 1)], sup, rtol=0, atol=1e-9 * node_x[-1])
        if not np.all(ok):
            raise _file_error('support_x', 'every support x must coincide with a node x', path)
        breaks = np.unique(np.concatenate([breaks, node_x[idx]]))
        cuts = np.searchsorted(node_x, breaks)
        if np.any(np.diff(cuts) < 2):
            raise _file_error('support_x', 'needs at least 3 nodes between neighbouring supports', path)
    # unity scaling over the file nodes
    flat = ordinates.transpose(1, 0, 2).reshape(-1, n_modes)  # x-major, y ascending
    dmx = np.abs(flat).max(axis=0)
    if np.any(dmx == 0):
        raise _file_error('mode_shapes', f'mode {int(np.argmin(dmx))} is identically zero', path)
    sign = first_large_sign(flat)
    unity = ordinates * (sign / dmx)[None, None, :]
    kind_raw = data.get('kind')
    if kind_raw is None:
        kind = ('unknown',) * n_modes
    else:
        kind = tuple(str(k) for k in np.atleast_1d(np.asarray(kind_raw, dtype=object)))
        if len(kind) != n_modes:
            raise _file_error('kind', f'needs one label per mode ({n_modes}), got {len(kind)}', path)
    omega = 2.0 * np.pi * freq
    if damping is None:
        ratios = _array(data, 'damping_ratios', path, 1, required=False)
        if ratios is None:
            zeta = np.zeros(n_modes)
        elif ratios.size != n_modes or np.any((ratios < 0) | (ratios >= 1)):
            raise _file_error('damping_ratios', f'needs {n_modes} values in [0, 1)', path)
        else:
            zeta = ratios
    else:
        zeta = damping_ratios(damping, omega, kind)
    curvature_x, curvature_values = _curvature_shapes(data, path, to_m, to_kg, n_modes, node_x, sign / dmx)
    shapes = ImportedModeShapes(node_x=node_x, line_y=line_y, ordinates=unity, support_x=breaks,
                                curvature_x=curvature_x, curvature_values=curvature_values)
    return ModalBasis(omega=omega, zeta=zeta, dmx=dmx, shapes=shapes, kind=kind)


def _curvature_shapes(data: Mapping, path, to_m: float, to_kg: float, n_modes: int, node_x: np.ndarray,
                      scale: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The optional ``curvature_x`` (n_c,) and ``curvature_shapes`` (n_modes, n_c) of a modes file: x (m) and
    the unity-scaled centreline curvature there (n_c, n_modes), 1/m² (``scale``: sign / DMX per mode)."""
    cx = _array(data, 'curvature_x', path, 1, required=False)
    cs = _array(data, 'curvature_shapes', path, 2, required=False)
    if cx is None and cs is None:
        return None, None
    if cx is None or cs is None:
        missing = 'curvature_x' if cx is None else 'curvature_shapes'
        raise _file_error(missing, 'is required with curvature_shapes / curvature_x (both or neither)', path)
    if cs.shape != (n_modes, cx.size):
        raise _file_error('curvature_shapes', f'must have shape (n_modes, n_curvature_x) = ({n_modes}, {cx.size}), '
                                              f'got {cs.shape}', path)
    cx = cx * to_m
    if np.any((cx < node_x[0]) | (cx > node_x[-1])):
        raise _file_error('curvature_x', f'must lie on the deck [{node_x[0]:g}, {node_x[-1]:g}] m', path)
    # mass-normalised curvature per length unit² and sqrt(mass unit) → 1/(m²·sqrt(kg)), then unity-scaled
    return cx, (cs / (to_m**2 * np.sqrt(to_kg))).T * scale[None, :]


def _read(path: Path) -> Mapping:
    suffix = path.suffix.lower()
    if suffix == '.npz':
        if not zipfile.is_zipfile(path):    # np.load would take other bytes for a pickle and say so
            raise _file_error('', 'not an .npz archive (a zip of .npy arrays, as numpy.savez writes)', path)
        with np.load(checked_npz(path, str(path), 'modes'), allow_pickle=False) as z:
            return {k: (z[k].item() if z[k].dtype.kind in 'US' and z[k].ndim == 0 else z[k]) for k in z.files}
    text = read_text(path, str(path), 'modes')
    if suffix == '.json':
        return json.loads(text)
    if suffix in ('.yaml', '.yml'):
        return yaml.safe_load(text)
    raise _file_error('', f'unknown extension {suffix!r}: use .yaml, .yml, .json or .npz', path)


def load_modes(path: str | Path, damping: Damping | float | Sequence[float] | None = None) -> ModalBasis:
    """Read an imported-modes file (.yaml/.yml/.json/.npz) into a unity-scaled ModalBasis.

    Raises FieldError (a ValueError; ``.field`` = ``'<path>:<offending key>'``) on invalid content."""
    path = Path(path)
    if not path.exists():
        raise _file_error('', 'file not found', path)
    checked_file(path, str(path), 'modes')
    try:
        data = _read(path)
    except (yaml.YAMLError, json.JSONDecodeError, OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        if isinstance(exc, FieldError):
            raise
        raise _file_error('', f'cannot parse the file: {exc}', path) from exc
    return modes_from_mapping(data, path, damping)


read_modes = load_modes  # alias (the scenario builder's name)


# ---------------------------------------------------------------------------------------------------
# writing

def export_modes(basis: ModalBasis, path: str | Path, y_lines: Sequence[float] | None = None, *,
                 description: str = '', include_damping: bool = True) -> Path:
    """Write a built-in beam's modes as an imported-modes file (format by extension).

    y_lines: lateral lines (m) of the deck grid, default (-b/2, 0, b/2) with b the deck width; nodes are
    the FE nodes on each line; ordinates are mass-normalised (unity-scaled × DMX), 1/sqrt(kg)."""
    shapes = basis.shapes
    if not isinstance(shapes, BeamModeShapes):
        raise TypeError('export_modes needs modes of the built-in beam (BeamModeShapes)')
    if y_lines is None:
        if shapes.node_width is None:
            raise FieldError('y_lines', 'give the lateral lines (m); the shapes carry no deck width')
        b = float(np.max(shapes.node_width))
        y_lines = (-b / 2, 0.0, b / 2)
    y_lines = np.unique(np.asarray(y_lines, dtype=float))
    x = np.tile(shapes.node_x, y_lines.size)
    y = np.repeat(y_lines, shapes.node_x.size)
    phi = (np.concatenate([shapes.node_values(float(yl)) for yl in y_lines], axis=0) * basis.dmx[None, :]).T
    arrays: dict = {
        'format': FORMAT,
        'description': description or 'exported from the vbi_twin built-in beam',
        'units': {'length': 'm', 'mass': 'kg', 'frequency': 'Hz'},
        'frequencies_hz': basis.frequencies_hz,
        'kind': list(basis.kind),
    }
    if include_damping:
        arrays['damping_ratios'] = basis.zeta
    if shapes.support_x is not None:
        arrays['support_x'] = np.asarray(shapes.support_x, dtype=float)
    arrays.update(x=x, y=y, mode_shapes=phi)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == '.npz':
        flat = {k: np.asarray(v) for k, v in arrays.items() if k != 'units'}
        flat.update({f'units_{k}': np.asarray(v) for k, v in arrays['units'].items()})
        return atomic_write(path, lambda out: np.savez_compressed(out, **flat))
    data = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in arrays.items()}
    if suffix == '.json':
        atomic_write_text(path, json.dumps(data))
    elif suffix in ('.yaml', '.yml'):
        header = (f'# vbi_twin imported-modes file ({FORMAT}); format: docs/modes_file.md\n'
                  '# mode_shapes: (n_modes, n_nodes) mass-normalised vertical ordinates, 1/sqrt(kg), + up\n')
        atomic_write_text(path, header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100))
    else:
        raise FieldError('path', f'unknown extension {suffix!r}: use .yaml, .yml, .json or .npz')
    return path
