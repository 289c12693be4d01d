"""Scenario files: YAML schema, validation, ``--set`` overrides, and building model objects.

``load_scenario`` and ``validate`` need only PyYAML; ``build`` and ``run`` (in ``builder``) import the
numerics on first use, so checking a file stays light.
"""

from __future__ import annotations

from typing import Any

from .loader import load_scenario, read_mapping, scenario_from_mapping, write_scenario
from .overrides import apply_overrides, parse_override, speed_override
from .schema import Scenario, find_problems, validate

__all__ = [
    'BuiltScenario', 'CrossingOutcome', 'Scenario', 'apply_overrides', 'build', 'find_problems', 'load_built',
    'load_scenario', 'parse_override', 'read_mapping', 'reference_point_only', 'run', 'scenario_from_mapping',
    'speed_override', 'static_flexibility', 'validate', 'with_traffic', 'write_scenario',
]

_LAZY = ('BuiltScenario', 'CrossingOutcome', 'build', 'load_built', 'reference_point_only', 'run', 'static_flexibility',
         'with_traffic')


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from . import builder
        return getattr(builder, name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
