"""Static influence lines of the FE beam: the displacement at fixed output points per unit load anywhere
on the deck, by one factorisation of the stiffness (the quasi-static part of a crossing's response)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse.linalg as spla

from ..errors import FieldError
from .beam import BeamModel, shape_function_matrix
from .modes import BeamModeShapes

__all__ = ['SOLVE_BLOCK_BYTES', 'StaticInfluence', 'static_influence_lines']


@dataclass(frozen=True, eq=False)
class StaticInfluence:
    """Static flexibility between load points and fixed output points (x_out, y_out).

    U: (n_dof, n_out) reduced displacement fields, U[:, j] = K⁻¹ n(x_out_j, y_out_j)ᵀ (by Maxwell
    reciprocity, the field whose ordinate at any load point is the displacement at output j).
    """

    beam: BeamModel
    x_out: np.ndarray
    y_out: np.ndarray
    U: np.ndarray

    @cached_property
    def lines(self):
        """The influence lines as Hermite-interpolated fields (``modes.BeamModeShapes``: one per output point)."""
        return BeamModeShapes(node_x=self.beam.node_x, nodal=self.beam.expand(self.U))

    def at(self, x_load: np.ndarray, y_load: np.ndarray | float = 0.0) -> np.ndarray:
        """(n_load, n_out) static vertical displacement (m, + up) at the output points per unit upward
        force (N) at each load point (x_load, y_load), flattened in order. Loads off the deck give 0.

        The interpolation of the mode shapes (``shape_function_matrix @ U`` without the sparse matrix: 35 µs
        instead of 230 µs for the 400 load points of a state batch, compiled, on a 2-core machine)."""
        return self.lines.values(np.ravel(x_load), np.broadcast_to(np.asarray(y_load, float), np.shape(x_load)).ravel())


SOLVE_BLOCK_BYTES = 32 * 2**20   # right-hand-side columns solved at once by static_influence_lines


def static_influence_lines(beam: BeamModel, x_out: np.ndarray, y_out: np.ndarray | float = 0.0,
                           derivative: int = 0) -> StaticInfluence:
    """Factorise K once (splu) and solve K U = N(x_out, y_out)ᵀ for all output points (m/N); with
    ``derivative=2`` the outputs are the curvature w″ at x_out (1/(m·N), Maxwell–Betti: the field whose
    ordinate at a load point is the curvature at the output per unit upward force there)."""
    x_out = np.atleast_1d(np.asarray(x_out, dtype=float)).ravel()
    y_out = np.broadcast_to(np.asarray(y_out, dtype=float), x_out.shape).copy()
    if not np.all(np.isfinite(x_out)) or np.any((x_out < 0) | (x_out > beam.length)):
        raise FieldError('x_out', f'output points must lie on the deck [0, {beam.length:g}] m')
    if not np.all(np.isfinite(y_out)):
        raise FieldError('y_out', 'output offsets must be finite (m)')
    N = shape_function_matrix(beam.node_x, x_out, y_out, derivative, dof_map=beam.dof_map)
    try:
        lu = spla.splu(beam.K.tocsc())
    except RuntimeError as exc:
        raise FieldError('supports', 'the beam is a mechanism (singular stiffness); add supports'
                             ) from exc
    # solved in blocks of output columns: the dense right-hand side and the solver's copy of it are one
    # block, not (DOFs × points) each (300 spans × 20 elements: 3.1 GB peak before, the estimate 2.3 GB)
    rhs = N.T.tocsc()
    U = np.empty((rhs.shape[0], rhs.shape[1]))
    width = max(1, SOLVE_BLOCK_BYTES // max(1, 8 * rhs.shape[0]))
    for lo in range(0, rhs.shape[1], width):
        hi = min(rhs.shape[1], lo + width)
        U[:, lo:hi] = lu.solve(rhs[:, lo:hi].toarray())
    return StaticInfluence(beam=beam, x_out=x_out, y_out=y_out, U=U)
