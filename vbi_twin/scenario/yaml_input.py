"""Reading untrusted YAML in bounded time and memory, with duplicate keys refused.

:func:`load_yaml` parses with :class:`BoundedLoader`, a ``yaml.SafeLoader`` that checks the document
while it is composed (before any Python object is built):

- nesting deeper than :data:`MAX_DEPTH` levels is refused (an alias counts with the depth of what it
  names), so no later recursive walk (copy, validation, messages) can overflow the stack;
- aliases may add at most :data:`ALIAS_BUDGET` nodes in total when expanded (``*a`` costs the size of
  the node ``&a`` names), so a few kilobytes of nested aliases ("billion laughs") cannot become billions
  of nodes;
- a mapping key given twice is refused, naming the key's dotted path and both lines;
- a text longer than :data:`MAX_BYTES` is refused before parsing.

Every refusal is a :class:`~vbi_twin.errors.FieldError` on one line.
"""

from __future__ import annotations

import sys
from typing import Any

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from ..bounded import LIMITS
from ..errors import FieldError
from .fields import join

__all__ = ['ALIAS_BUDGET', 'MAX_BYTES', 'MAX_DEPTH', 'BoundedLoader', 'describe_yaml_error', 'load_yaml']

MAX_DEPTH = 50                 # nesting levels of mappings and lists (the scenario schema needs 5)
ALIAS_BUDGET = 10_000          # nodes that alias expansion may add to one document
MAX_BYTES = LIMITS['scenario']  # a scenario with 100,000 sensors is about 4 MB
_MERGE_TAG = 'tag:yaml.org,2002:merge'


class YamlLimitError(yaml.MarkedYAMLError):
    """A document refused by :class:`BoundedLoader`; ``field`` is the dotted path where it happened."""

    def __init__(self, field: str, problem: str, mark: yaml.Mark | None) -> None:
        super().__init__(problem=problem, problem_mark=mark)
        self.field = field


class BoundedLoader(yaml.SafeLoader):
    """SafeLoader with a depth limit, an alias-expansion budget and duplicate keys refused (see module doc)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._path: list[str | int] = []
        self._size: dict[int, int] = {}       # id(node) -> nodes in its full expansion
        self._height: dict[int, int] = {}     # id(node) -> nesting levels below it
        self._keys: dict[int, dict[tuple[str, str], tuple[int, int]]] = {}   # id(mapping) -> key -> (line, col)
        self._expanded = 0

    def _where(self, drop: int = 0) -> str:
        """Dotted path of the node being composed (without its last ``drop`` parts)."""
        parts = self._path[:len(self._path) - drop]
        out = ''
        for part in parts[:8]:
            out = join(out, part)
        return out if len(parts) <= 8 else f'{out}...({len(parts)} levels)'     # deep nesting: abbreviated

    def compose_node(self, parent: Node | None, index: Any) -> Node:
        """The next node, with the limits checked (``index``: the key node for a mapping value, None for
        a key, the position for a list item)."""
        element: str | int | None = None
        if isinstance(parent, SequenceNode):
            element = int(index)
        elif isinstance(parent, MappingNode):
            element = str(index.value) if isinstance(index, ScalarNode) else '<key>'
        if element is not None:
            self._path.append(element)
        try:
            depth = len(self._path)
            if self.check_event(yaml.AliasEvent):
                return self._alias(depth)
            if depth >= MAX_DEPTH and self.check_event(yaml.CollectionStartEvent):
                raise YamlLimitError(self._where(), f'nested deeper than {MAX_DEPTH} levels',
                                     self.peek_event().start_mark)
            node = super().compose_node(parent, index)
            self._measure(node)
            if isinstance(parent, MappingNode) and index is None:
                self._check_duplicate(parent, node)
            return node
        finally:
            if element is not None:
                self._path.pop()

    def _alias(self, depth: int) -> Node:
        event = self.peek_event()
        target = self.anchors.get(event.anchor)
        if target is not None:
            self._expanded += self._size.get(id(target), 1)
            if self._expanded > ALIAS_BUDGET:
                raise YamlLimitError(self._where(), f'aliases expand to more than {ALIAS_BUDGET} nodes '
                                                    f'(at *{event.anchor}); write the values out',
                                     event.start_mark)
            if depth + self._height.get(id(target), 0) > MAX_DEPTH:
                raise YamlLimitError(self._where(), f'alias *{event.anchor} nests deeper than {MAX_DEPTH} levels',
                                     event.start_mark)
        return super().compose_node(None, None)

    def _measure(self, node: Node) -> None:
        """Expanded size and height of a freshly composed node, from its children's."""
        if isinstance(node, SequenceNode):
            children = node.value
        elif isinstance(node, MappingNode):
            children = [n for pair in node.value for n in pair]
            self._keys.pop(id(node), None)
        else:
            self._size[id(node)] = 1
            self._height[id(node)] = 0
            return
        self._size[id(node)] = 1 + sum(self._size.get(id(c), 1) for c in children)
        self._height[id(node)] = 1 + max((self._height.get(id(c), 0) for c in children), default=0)

    def _check_duplicate(self, mapping: MappingNode, key: Node) -> None:
        """Refuse a scalar key already given in this mapping (merge keys ``<<`` excepted)."""
        if not isinstance(key, ScalarNode) or key.tag == _MERGE_TAG:
            return
        seen = self._keys.setdefault(id(mapping), {})
        here = (key.start_mark.line + 1, key.start_mark.column + 1)
        first = seen.setdefault((key.tag, key.value), here)
        if first is here:
            return
        where = (f'lines {first[0]} and {here[0]}' if first[0] != here[0]
                 else f'line {here[0]}, columns {first[1]} and {here[1]}')
        raise YamlLimitError(join(self._where(drop=1), str(key.value)),
                             f'duplicate key {key.value!r} ({where}); give each key once', None)


def describe_yaml_error(exc: yaml.YAMLError) -> str:
    """One line for a PyYAML error: ``YAML syntax error at line L, column C: <problem>``."""
    if isinstance(exc, yaml.reader.ReaderError):       # a NUL or other control character, bad UTF-8
        what = f'character #x{exc.character:04x}' if isinstance(exc.character, int) else 'byte'
        return f'unacceptable {what} at position {exc.position} ({exc.reason}): YAML text only'
    mark = getattr(exc, 'problem_mark', None)
    where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
    problem = getattr(exc, 'problem', None) or 'invalid YAML'
    return f'YAML syntax error{where}: {problem}'


def load_yaml(text: str, field: str, source: str, prefix: str = '') -> Any:
    """The YAML document in ``text``, checked by :class:`BoundedLoader`.

    Problems raise FieldError: syntax errors as ``field``, limits and duplicate keys at the dotted
    path where they occur, after ``prefix`` (``field`` when at the top); ``source`` names the text in
    messages (a file path, or ``--set key``).
    """
    if len(text) > MAX_BYTES:
        raise FieldError(field, f'{source}: larger than {MAX_BYTES // 2**20} MB')
    loader = None
    try:
        loader = BoundedLoader(text)          # the reader checks the characters here
        return loader.get_single_data()
    except YamlLimitError as exc:
        mark = exc.problem_mark
        at = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
        inner = exc.field
        where = (prefix + inner if inner.startswith('[') or not prefix else f'{prefix}.{inner}') if inner else field
        raise FieldError(where, f'{source}{at}: {exc.problem}') from None
    except yaml.YAMLError as exc:
        raise FieldError(field, f'{source}: {describe_yaml_error(exc)}') from None
    except ValueError:                 # an integer of more than 4300 digits (int() refuses it)
        raise FieldError(field, f'{source}: an integer of more than {sys.get_int_max_str_digits()} digits '
                                f'(not a physical value)') from None
    finally:
        if loader is not None:
            loader.dispose()
