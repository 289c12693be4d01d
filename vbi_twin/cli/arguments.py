"""Argument types shared by the subcommands (argparse ``type=`` callables whose errors name the option)."""

from __future__ import annotations

import argparse
import math

__all__ = ['bounded_float', 'speed_or_auto']


def bounded_float(name: str, text: str, strict: bool, unit: str = '', what: str = 'a number') -> float:
    """``text`` as a finite float > 0 (``strict``) or ≥ 0; argparse.ArgumentTypeError naming ``name``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{name}: must be {what}, got {text!r}') from None
    if not (math.isfinite(value) and (value > 0 if strict else value >= 0)):
        raise argparse.ArgumentTypeError(f'{name}: must be {"> 0" if strict else "≥ 0"}{unit}, got {text}')
    return value


def speed_or_auto(text: str) -> float | str:
    """``--speed V|auto`` (``bag compare``, ``bag estimate``): 'auto' (any case) or a speed > 0 m/s."""
    if text.strip().lower() == 'auto':
        return 'auto'
    return bounded_float('--speed', text, strict=True, unit=' m/s', what="a speed in m/s or 'auto'")
