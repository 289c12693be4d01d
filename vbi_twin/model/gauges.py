"""Strain gauges and displacement sensors: deck outputs linear in the displacement field.

- A **displacement sensor** at (x, y) reads the vertical displacement w + y·θ (m, + up).
- A **strain gauge** at x on the fibre z (m from the neutral axis, + up, negative below it) reads the
  longitudinal bending strain ε = −z·w″ (m/m, tension +): a span sagging under its load has w″ > 0 (w is
  + up), so its bottom fibre (z < 0) is in tension, ε > 0.

Each output is ``Σ_r c_r ξ_r`` over the retained modes (``c_r`` = φ_r(x, y), or −z·φ_r″(x)) plus the static
contribution of the modes left out under the actual contact loads (the mode-acceleration correction of
``response.truncation_correction``): strain converges slowly in modes (its modal series goes like 1/r
where the displacement's goes like 1/r³ on a simple span), so without it a few retained modes miss a
visible share of the strain under a wheel. The full static flexibility is the FE beam's
(``influence.static_influence_lines``, curvature outputs with ``derivative=2``) or, for imported modes, the
modal one over every mode of the file.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .beam import BeamModel
from .influence import static_influence_lines
from .modes import ModalBasis

__all__ = ['GAUGE_KINDS', 'DeckGauges', 'GaugeFlexibility']

GAUGE_KINDS = ('strain', 'displacement')


def _rows(basis: ModalBasis, kind: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(n, m) output per unit modal coordinate of each mode of ``basis``."""
    rows = np.zeros((x.size, basis.n_modes))
    disp = kind == 'displacement'
    if disp.any():
        rows[disp] = basis.shapes.values(x[disp], y[disp])
    if (~disp).any():
        rows[~disp] = -z[~disp, None] * basis.shapes.curvatures(x[~disp])
    return rows


@dataclass(frozen=True, eq=False)
class GaugeFlexibility:
    """Static output at the gauges per unit upward force at load points: ``.at(x_load, y_load)`` →
    (n_load, n_gauges), m/N for displacement, (m/m)/N for strain. Built from FE influence lines or modes."""

    parts: tuple            # (flexibility with .at, column indices, column scale) per output family

    def at(self, x_load: np.ndarray, y_load: np.ndarray | float = 0.0) -> np.ndarray:
        x_load = np.ravel(x_load)
        n = sum(cols.size for _, cols, _ in self.parts)
        out = np.empty((x_load.size, n))
        for flex, cols, scale in self.parts:
            out[:, cols] = flex.at(x_load, y_load) * scale[None, :]
        return out


@dataclass(frozen=True, eq=False)
class _ModalRowsFlexibility:
    """Σ_r φ_r(load) c_r DMX_r²/ω_r² over the modes of ``basis``, ``rows`` (n, m) the outputs' c_r."""

    basis: ModalBasis
    rows: np.ndarray

    def at(self, x_load: np.ndarray, y_load: np.ndarray | float = 0.0) -> np.ndarray:
        w = self.basis.dmx**2 / self.basis.omega**2
        phi_load = self.basis.shapes.values(np.atleast_1d(x_load), y_load)
        return (phi_load * w) @ self.rows.T


@dataclass(frozen=True, eq=False)
class DeckGauges:
    """The strain gauges and displacement sensors of a scenario on the retained modes ``bridge``.

    names, kind ('strain' | 'displacement'), x, y, z (m; z of a strain gauge's fibre, 0 otherwise);
    ``rows`` (n, m) output per unit modal coordinate of the retained modes; ``full`` the static
    flexibility of the whole structure, ``retained`` that of the retained modes (their difference, under
    the contact loads, is the static share of the omitted modes)."""

    names: tuple[str, ...]
    kind: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    rows: np.ndarray
    full: GaugeFlexibility | _ModalRowsFlexibility
    retained: _ModalRowsFlexibility

    @classmethod
    def build(cls, names: Sequence[str], kind: Sequence[str], x: Sequence[float], y: Sequence[float],
              z: Sequence[float], bridge: ModalBasis, all_modes: ModalBasis, beam: BeamModel | None
              ) -> DeckGauges:
        """Gauges on the retained modes ``bridge`` of ``all_modes``; ``beam`` (None for imported modes)
        gives the exact static flexibility."""
        kind_a = np.asarray(list(kind), dtype=object)
        bad = [k for k in kind_a if k not in GAUGE_KINDS]
        if bad:
            raise ValueError(f'gauge kinds must be {GAUGE_KINDS}, got {bad}')
        xa, ya, za = (np.asarray(v, float).reshape(-1) for v in (x, y, z))
        if beam is not None:
            parts = []
            disp = np.flatnonzero(kind_a == 'displacement')
            strain = np.flatnonzero(kind_a == 'strain')
            if disp.size:
                parts.append((static_influence_lines(beam, xa[disp], ya[disp]), disp, np.ones(disp.size)))
            if strain.size:
                parts.append((static_influence_lines(beam, xa[strain], 0.0, derivative=2), strain, -za[strain]))
            full: GaugeFlexibility | _ModalRowsFlexibility = GaugeFlexibility(tuple(parts))
        else:
            full = _ModalRowsFlexibility(all_modes, _rows(all_modes, kind_a, xa, ya, za))
        rows = _rows(bridge, kind_a, xa, ya, za)
        return cls(names=tuple(names), kind=kind_a, x=xa, y=ya, z=za, rows=rows, full=full,
                   retained=_ModalRowsFlexibility(bridge, rows))

    def subset(self, names: Sequence[str], bridge: ModalBasis, all_modes: ModalBasis, beam: BeamModel | None
               ) -> DeckGauges:
        """The gauges ``names`` (in that order) on the same modes."""
        idx = [self.names.index(name) for name in names]
        return DeckGauges.build([self.names[i] for i in idx], [self.kind[i] for i in idx], self.x[idx], self.y[idx],
                                self.z[idx], bridge, all_modes, beam)

    @property
    def n(self) -> int:
        """Number of gauges."""
        return len(self.names)

    def residual_at(self, x_load: np.ndarray, y_load: np.ndarray | float = 0.0) -> np.ndarray:
        """(n_load, n) static output per unit upward force of the modes left out of the retained ones."""
        return self.full.at(x_load, y_load) - self.retained.at(x_load, y_load)

    def values(self, xi: np.ndarray, contact_x: np.ndarray, contact_y: np.ndarray, contact_force: np.ndarray
               ) -> np.ndarray:
        """(nt, n) outputs from modal coordinates xi (nt, m) and the contact loads (compressive, N) at
        contact_x (nt, nc), contact_y (nc,): the modal sum plus the omitted modes' static share."""
        xi = np.atleast_2d(xi)
        contact_x = np.atleast_2d(contact_x)
        contact_force = np.atleast_2d(contact_force)
        nt, nc = contact_x.shape
        out = xi @ self.rows.T
        if nc:
            y = np.broadcast_to(np.asarray(contact_y, float), (nt, nc)).ravel()
            G = self.residual_at(contact_x.ravel(), y).reshape(nt, nc, self.n)
            out -= np.einsum('tjo,tj->to', G, contact_force)
        return out

    def history(self, result) -> np.ndarray:
        """(nt, n) outputs over a simulated crossing (``SimulationResult``), in blocks of steps."""
        from .response import time_blocks

        nt = result.t.size
        out = np.empty((nt, self.n))
        for b in time_blocks(nt, 4 * result.contact_x.shape[1] * max(self.n, 1) * 8):
            out[b] = self.values(result.xi[b], result.contact_x[b], result.contact_y, result.contact_force[b])
        return out

    def static(self, x_load: np.ndarray, y_load: np.ndarray | float, loads: np.ndarray) -> np.ndarray:
        """(n,) static outputs of the whole structure under downward loads (N) at (x_load, y_load)."""
        return -(np.asarray(loads, float) @ self.full.at(np.ravel(x_load), y_load))
