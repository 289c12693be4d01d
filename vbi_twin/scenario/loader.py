"""Loading scenario files (YAML) with overrides, and writing them back atomically."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, BinaryIO

import yaml

from .errors import ScenarioError
from .overrides import apply_overrides
from .schema import Scenario, validate

__all__ = ['atomic_write', 'load_scenario', 'read_mapping', 'scenario_from_mapping', 'write_scenario']


def atomic_write(path: str | Path, writer: Callable[[BinaryIO], object]) -> Path:
    """Write a file atomically: ``writer(handle)`` fills a temporary file in the same folder, which then
    replaces ``path`` (``os.replace``) with the usual permissions (0666 less the umask). Parents are made."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as out:
            writer(out)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_mapping(path: str | Path) -> dict[str, Any]:
    """The YAML mapping in ``path``; unreadable files and YAML syntax errors are ScenarioErrors."""
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except FileNotFoundError:
        raise ScenarioError('scenario', f'no such file: {path}') from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError('scenario', f'cannot read {path}: {exc}') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
        problem = getattr(exc, 'problem', None) or 'invalid YAML'
        raise ScenarioError('scenario', f'{path}: YAML syntax error{where}: {problem}') from None
    if not isinstance(data, dict):
        raise ScenarioError('scenario', f'{path}: must hold a mapping (bridge, vehicles, ...), got '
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


def write_scenario(data: dict[str, Any], path: str | Path) -> Path:
    """Write a scenario mapping to ``path`` as YAML, atomically (temp file then os.replace)."""
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, allow_unicode=True)
    return atomic_write(path, lambda out: out.write(text.encode('utf-8')))
