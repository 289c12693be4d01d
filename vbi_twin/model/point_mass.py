"""A non-structural point mass on the deck: the one type of the model (``beam.build_beam``) and of the scenario
(``bridge.point_masses``). A plain dataclass, so the scenario schema imports it without numpy."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ['PointMass']


@dataclass(frozen=True)
class PointMass:
    """A point mass (kg) at deck position x (m), lateral offset y (m, + left)."""

    x: float
    mass: float
    y: float = 0.0
