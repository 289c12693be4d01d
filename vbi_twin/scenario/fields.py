"""Small typed readers for one YAML mapping: every value checked, every unknown key refused.

Each reader raises :class:`FieldError` naming the dotted field and the allowed range, e.g.
``vehicles[0].speed: must be > 0 m/s (got -3)``.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Sequence
from typing import Any

from ..errors import FieldError

__all__ = ['Fields', 'describe_range', 'join', 'show']

_MISSING: Any = object()


def join(path: str, key: str | int) -> str:
    """Dotted field name of ``key`` inside ``path`` (``vehicles[0]`` + ``speed``)."""
    if isinstance(key, int):
        return f'{path}[{key}]'
    return f'{path}.{key}' if path else key


def show(value: Any) -> str:
    """Short rendering of a user value for an error message."""
    if isinstance(value, float):
        return f'{value:g}'
    if isinstance(value, (dict, list)):
        text = repr(value)
        return text if len(text) <= 40 else text[:37] + '...'
    return repr(value) if isinstance(value, str) else str(value)


def describe_range(gt: float | None = None, ge: float | None = None, lt: float | None = None,
                   le: float | None = None, unit: str = '') -> str:
    """'> 0 m/s', 'in (0, 1]', ... for an error message."""
    lower = (gt, '(') if gt is not None else (ge, '[') if ge is not None else None
    upper = (lt, ')') if lt is not None else (le, ']') if le is not None else None
    suffix = f' {unit}' if unit else ''
    if lower and upper:
        return f'in {lower[1]}{lower[0]:g}, {upper[0]:g}{upper[1]}{suffix}'
    if lower:
        return f'{">" if gt is not None else ">="} {lower[0]:g}{suffix}'
    if upper:
        return f'{"<" if lt is not None else "<="} {upper[0]:g}{suffix}'
    return f'in {unit}' if unit else ''


def _suggest(key: str, allowed: Sequence[str]) -> str:
    close = difflib.get_close_matches(key, list(allowed), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ''


def as_number(value: Any, field: str, *, gt: float | None = None, ge: float | None = None,
              lt: float | None = None, le: float | None = None, unit: str = '') -> float:
    """A finite real within the bounds (YAML strings such as '1e-5' are accepted as numbers)."""
    rng = describe_range(gt, ge, lt, le, unit)
    rng_text = f' {rng}' if rng else ''
    number = value
    if isinstance(value, str):
        try:
            number = float(value)
        except ValueError:
            raise FieldError(field, f'must be a number{rng_text} (got {show(value)})') from None
    if isinstance(number, bool) or not isinstance(number, (int, float)):
        raise FieldError(field, f'must be a number{rng_text} (got {show(value)})')
    number = float(number)
    if not math.isfinite(number):
        raise FieldError(field, f'must be a finite number{rng_text} (got {show(value)})')
    ok = ((gt is None or number > gt) and (ge is None or number >= ge) and (lt is None or number < lt)
          and (le is None or number <= le))
    if not ok:
        raise FieldError(field, f'must be {rng} (got {show(value)})')
    return number


def as_integer(value: Any, field: str, *, ge: int | None = None, le: int | None = None) -> int:
    """An integer within [ge, le]."""
    rng = describe_range(ge=ge, le=le)
    what = f'an integer {rng}' if rng else 'an integer'
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise FieldError(field, f'must be {what} (got {show(value)})')
    if (ge is not None and value < ge) or (le is not None and value > le):
        raise FieldError(field, f'must be {what} (got {show(value)})')
    return int(value)


class Fields:
    """Reader of one mapping found at the dotted ``path``; keys outside ``allowed`` are errors."""

    def __init__(self, data: Any, path: str, allowed: Iterable[str]) -> None:
        self.path = path
        self.allowed = tuple(allowed)
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise FieldError(path or 'scenario', f'must be a mapping of {", ".join(self.allowed)} '
                                                    f'(got {show(data)})')
        for key in data:
            if not isinstance(key, str) or key not in self.allowed:
                raise FieldError(join(path, str(key)), f'unknown key{_suggest(str(key), self.allowed)}; '
                                                          f'allowed here: {", ".join(self.allowed)}')
        self.data: dict[str, Any] = data

    def field(self, key: str) -> str:
        """Dotted name of ``key``."""
        return join(self.path, key)

    def has(self, key: str) -> bool:
        """True when ``key`` is present and not null."""
        return self.data.get(key) is not None

    def raw(self, key: str, default: Any = _MISSING) -> Any:
        """The value as given, or ``default``; a missing required key is an error."""
        value = self.data.get(key)
        if value is None:
            if default is _MISSING:
                raise FieldError(self.field(key), 'is required')
            return default
        return value

    def number(self, key: str, default: Any = _MISSING, *, gt: float | None = None, ge: float | None = None,
               lt: float | None = None, le: float | None = None, unit: str = '') -> float:
        """A finite float within the bounds (unit used in messages)."""
        value = self.data.get(key)
        if value is None:
            if default is _MISSING:
                rng = describe_range(gt, ge, lt, le, unit)
                raise FieldError(self.field(key), f'is required: a number {rng}'.rstrip())
            return default
        return as_number(value, self.field(key), gt=gt, ge=ge, lt=lt, le=le, unit=unit)

    def integer(self, key: str, default: Any = _MISSING, *, ge: int | None = None, le: int | None = None) -> int:
        """An integer within [ge, le]."""
        value = self.data.get(key)
        if value is None:
            if default is _MISSING:
                raise FieldError(self.field(key), f'is required: an integer {describe_range(ge=ge, le=le)}'.rstrip())
            return default
        return as_integer(value, self.field(key), ge=ge, le=le)

    def choice(self, key: str, options: Sequence[str], default: Any = _MISSING) -> str:
        """One of ``options``."""
        value = self.data.get(key)
        if value is None:
            if default is _MISSING:
                raise FieldError(self.field(key), f'is required: one of {", ".join(options)}')
            return default
        if not isinstance(value, str) or value not in options:
            hint = _suggest(value, options) if isinstance(value, str) else ''
            raise FieldError(self.field(key), f'must be one of {", ".join(options)} (got {show(value)}){hint}')
        return value

    def string(self, key: str, default: Any = _MISSING) -> str:
        """A non-empty string (a number given with ``--set`` is read as the text it was written as)."""
        value = self.data.get(key)
        value = getattr(value, 'text', value)          # scenario.overrides.OverrideFloat / OverrideInt
        if value is None:
            if default is _MISSING:
                raise FieldError(self.field(key), 'is required: a string')
            return default
        if not isinstance(value, str) or not value.strip():
            raise FieldError(self.field(key), f'must be a non-empty string (got {show(value)})')
        return value

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        """true or false."""
        value = self.data.get(key)
        if value is None:
            if default is _MISSING:
                raise FieldError(self.field(key), 'is required: true or false')
            return default
        if not isinstance(value, bool):
            raise FieldError(self.field(key), f'must be true or false (got {show(value)})')
        return value

    def sequence(self, key: str, default: Any = _MISSING, *, min_len: int = 0) -> list[Any]:
        """A list with at least ``min_len`` items."""
        value = self.data.get(key)
        if value is None:
            if default is _MISSING:
                raise FieldError(self.field(key), f'is required: a list of at least {min_len} item(s)')
            return default
        if not isinstance(value, list):
            raise FieldError(self.field(key), f'must be a list (got {show(value)})')
        if len(value) < min_len:
            raise FieldError(self.field(key), f'needs at least {min_len} item(s) (got {len(value)})')
        return value
