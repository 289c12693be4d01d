"""Numbers as a JSON report holds them: a finite float, or None (JSON null) for NaN and ±inf."""

from __future__ import annotations

import math

__all__ = ['finite_or_none']


def finite_or_none(value: float | None) -> float | None:
    """``float(value)`` if finite, else None (also for None): what every summary writes for a number."""
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None
