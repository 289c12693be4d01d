"""Loading scenario files (YAML, read by ``yaml_input``) with overrides, and writing them back atomically.

``atomic_write`` is re-exported from :mod:`vbi_twin.atomic` for older importers."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from ..atomic import atomic_write, atomic_write_text
from ..bounded import read_text
from ..errors import FieldError
from .overrides import OverrideFloat, OverrideInt, apply_overrides
from .schema import Scenario, validate
from .yaml_input import MAX_BYTES, load_yaml

__all__ = ['atomic_write', 'load_scenario', 'read_mapping', 'scenario_from_mapping', 'write_scenario']


def read_mapping(path: str | Path) -> dict[str, Any]:
    """The YAML mapping in ``path``; unreadable files, YAML syntax errors, duplicate keys and documents past
    the nesting or alias limits (``yaml_input``) are FieldErrors."""
    path = Path(path)
    text = read_text(path, 'scenario', 'scenario', MAX_BYTES)
    data = load_yaml(text, 'scenario', str(path))
    if not isinstance(data, dict):
        raise FieldError('scenario', f'{path}: must hold a mapping (bridge, vehicles, ...), got '
                                        f'{type(data).__name__}')
    return data


def load_scenario(path: str | Path, overrides: Iterable[str] = ()) -> Scenario:
    """Read, override (``["vehicles.0.speed=12.5", ...]``) and validate a scenario file.

    Relative paths inside the file (imported modes, road profiles) start from the file's folder.
    """
    path = Path(path)
    data = apply_overrides(read_mapping(path), overrides)
    return validate(data, base_dir=path.resolve().parent, source=path)


def scenario_from_mapping(data: dict[str, Any], base_dir: str | Path = '.',
                          overrides: Iterable[str] = ()) -> Scenario:
    """Validate a scenario given as a mapping (tests, programmatic use)."""
    return validate(apply_overrides(data, overrides), base_dir=Path(base_dir))


class _ScenarioDumper(yaml.SafeDumper):
    """Safe YAML, where a number given with ``--set`` (OverrideFloat / OverrideInt) is the number it is."""


_ScenarioDumper.add_representer(OverrideFloat, yaml.representer.SafeRepresenter.represent_float)
_ScenarioDumper.add_representer(OverrideInt, yaml.representer.SafeRepresenter.represent_int)


def scenario_yaml(data: dict[str, Any]) -> str:
    """A scenario mapping as YAML text (block style for mappings, flow style for short lists)."""
    return yaml.dump(data, Dumper=_ScenarioDumper, sort_keys=False, default_flow_style=None, allow_unicode=True)


def write_scenario(data: dict[str, Any], path: str | Path) -> Path:
    """Write a scenario mapping to ``path`` as YAML, atomically (temp file then os.replace)."""
    text = scenario_yaml(data)
    return atomic_write_text(path, text)
