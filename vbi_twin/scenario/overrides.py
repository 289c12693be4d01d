"""``--set dotted.key=value`` overrides applied to a scenario mapping before validation.

A ``*`` in the key stands for every item of a list (``vehicles.*.speed=3``); ``--speed V`` is the
override :func:`speed_override` returns, so a speed takes the same path and the same check as any
other field.
"""

from __future__ import annotations

import contextlib
import copy
import re
from collections.abc import Iterable
from typing import Any

from ..errors import FieldError
from .yaml_input import MAX_DEPTH, load_yaml

__all__ = ['apply_overrides', 'parse_override', 'speed_override']

_BRACKET = re.compile(r'\[(\d+)\]')


def parse_override(text: str) -> tuple[list[str | int], Any]:
    """``'vehicles.0.speed=2.5'`` (or ``vehicles[0].speed=2.5``) -> (['vehicles', 0, 'speed'], 2.5).

    The value is parsed as YAML (``1e3`` and other float spellings as numbers, ``[1, 2]`` as a list,
    ``null`` as removal of the key). The value is read like a scenario file (``yaml_input``): a mapping
    with a key given twice, or past the nesting or alias limits, is refused.
    """
    if '=' not in text:
        raise FieldError(f'--set {text}', 'must look like dotted.key=value, e.g. vehicles.0.speed=2.5')
    key, _, raw = text.partition('=')
    key = _BRACKET.sub(r'.\1', key.strip())
    parts = key.split('.')
    if not key or any(not p for p in parts):
        raise FieldError(f'--set {text}', 'the key must be dotted names, e.g. simulation.dt or vehicles.0.speed')
    if len(parts) > MAX_DEPTH:
        raise FieldError(f'--set {key[:40]}...', f'the key has {len(parts)} parts; at most {MAX_DEPTH}')
    path: list[str | int] = [int(p) if p.isdigit() else p for p in parts]
    value = load_yaml(raw, f'--set {key}', 'the value', prefix=_show_path(path)) if raw.strip() else None
    if isinstance(value, str):
        with contextlib.suppress(ValueError):
            value = float(value)  # YAML 1.1 reads '1e-5' as a string
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (OverrideFloat if isinstance(value, float) else OverrideInt)(value)
        value.text = raw.strip()           # a string field reads the text as given (--set name=inf is 'inf')
    return path, value


class OverrideInt(int):
    """An integer given with ``--set``; ``text`` is how it was written (for a field that is a string)."""

    text: str


class OverrideFloat(float):
    """A number given with ``--set``; ``text`` is how it was written (for a field that is a string)."""

    text: str


def _show_path(path: list[str | int]) -> str:
    out = ''
    for p in path:
        out += f'[{p}]' if isinstance(p, int) else (f'.{p}' if out else p)
    return out


def speed_override(speed: float) -> str:
    """The override putting every vehicle at ``speed`` (m/s): what ``--speed V`` means."""
    return f'vehicles.*.speed={float(speed)!r}'


def _expand(data: Any, path: list[str | int]) -> list[list[str | int]]:
    """``path`` with each ``*`` replaced by every index of the list it stands in."""
    if '*' not in path:
        return [path]
    k = path.index('*')
    node: Any = data
    for part in path[:k]:
        node = node.get(part if isinstance(part, str) else str(part)) if isinstance(node, dict) else (
            node[part] if isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node) else None)
    if not isinstance(node, list):
        raise FieldError(_show_path(path[:k]) or '*', 'is not a list, so * (every item) cannot apply')
    return [p for i in range(len(node)) for p in _expand(data, path[:k] + [i] + path[k + 1:])]


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """A deep copy of ``data`` with each ``dotted.key=value`` set (missing mapping keys are created;
    list indices must exist; ``*`` stands for every item of a list; a null value removes the key)."""
    result = copy.deepcopy(data) if data is not None else {}
    for text in overrides:
        parsed, value = parse_override(text)
        for path in _expand(result, parsed):
            _set(result, path, copy.deepcopy(value), text)
    return result


def _set(result: dict[str, Any], path: list[str | int], value: Any, text: str) -> None:
    """Set one concrete ``path`` of ``result`` to ``value`` (``text``: the override, for messages)."""
    node: Any = result
    for depth, part in enumerate(path[:-1]):
        here = _show_path(path[:depth + 1])
        if isinstance(node, list):
            if not isinstance(part, int) or not (0 <= part < len(node)):
                raise FieldError(here, f'list index must be in [0, {len(node) - 1}] (got {part!r})')
            node = node[part]
        elif isinstance(node, dict):
            key = part if isinstance(part, str) else str(part)
            if node.get(key) is None:
                node[key] = [] if isinstance(path[depth + 1], int) else {}
            node = node[key]
        else:
            raise FieldError(here, f'is a value ({node!r}), not a mapping or list; cannot set {text!r}')
    last = path[-1]
    target = _show_path(path)
    if isinstance(node, list):
        if not isinstance(last, int) or not (0 <= last <= len(node)):
            raise FieldError(target, f'list index must be in [0, {len(node)}] (got {last!r})')
        if last == len(node):
            node.append(value)
        else:
            node[last] = value
    elif isinstance(node, dict):
        key = last if isinstance(last, str) else str(last)
        if value is None:
            node.pop(key, None)
        else:
            node[key] = value
    else:
        raise FieldError(target, f'its parent is a value, not a mapping; cannot set {text!r}')
