"""The package's layering, read from the source: every import (function-level ones included) parsed with ast.

Layers, lowest first (docs/ARCHITECTURE.md): model ← scenario ← {signals, bags} ← analysis ← {ros, sweep} ← cli.
A module imports only from its own layer's package or lower ones; the shared base (errors, atomic, bounded, numbers,
lazy_names, config_dir, the package itself) is importable by all and imports no layer. Nothing outside cli/
imports cli/, the module graph has no cycle, model/ imports no YAML and no ROS, and rclpy is imported only in
ros/ (and by bags/ to serialise an rclpy message it is handed).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / 'vbi_twin'

#: layer rank of each subpackage (and of the two top-level modules that are not shared base)
RANK = {'model': 0, 'scenario': 1, 'signals': 2, 'bags': 2, 'analysis': 3, 'plots': 3, 'ros': 4, 'sweep': 4,
        'cli': 5, 'warmup': 5}
BASE = {'vbi_twin', 'vbi_twin.errors', 'vbi_twin.atomic', 'vbi_twin.numbers', 'vbi_twin.lazy_names',
        'vbi_twin.config_dir', 'vbi_twin.bounded'}
#: imports between two packages of one rank, with the reason
PEER_IMPORTS = {('vbi_twin.signals.quality', 'vbi_twin.bags.errors'): 'the quality gate raises BagQualityError'}
ROS_MODULES = ('rclpy', 'rosbag2_py', 'launch', 'launch_ros', 'ament_index_python')


def _modules() -> dict[str, Path]:
    mods = {}
    for path in sorted(PACKAGE.rglob('*.py')):
        parts = path.relative_to(PACKAGE.parent).with_suffix('').parts
        name = '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)
        mods[name] = path
    return mods


MODULES = _modules()


def _imports(name: str) -> tuple[set[str], set[str]]:
    """(project modules, third-party top-level names) that module ``name`` imports anywhere in its body."""
    path = MODULES[name]
    package = name if path.name == '__init__.py' else name.rpartition('.')[0]
    project, external = set(), set()
    for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split('.')[:len(package.split('.')) - node.level + 1]
                module = '.'.join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ''
            targets = [module] + [f'{module}.{alias.name}' for alias in node.names]
        else:
            continue
        for target in targets:
            if target.split('.')[0] == 'vbi_twin':
                if target in MODULES and target != name:
                    project.add(target)
            else:
                external.add(target.split('.')[0])
    return project, external


IMPORTS = {name: _imports(name) for name in MODULES}      # parsed once
GRAPH = {name: imports[0] for name, imports in IMPORTS.items()}


def _layer(name: str) -> str | None:
    """The layer of a module (None for the shared base)."""
    return None if name in BASE else name.split('.')[1]


def test_every_module_has_a_layer():
    assert {_layer(m) for m in MODULES} - {None} <= set(RANK), 'a new subpackage needs a rank in RANK'


def test_no_import_cycle_counting_function_level_imports():
    state: dict[str, int] = {}          # 1: on the current path, 2: done
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for dep in sorted(GRAPH[node]):
            if state.get(dep) == 1:
                cycles.append(path[path.index(dep):] + [dep])
            elif dep not in state:
                visit(dep, path + [dep])
        state[node] = 2

    for name in sorted(GRAPH):
        if name not in state:
            visit(name, [name])
    assert not cycles, '\n'.join(' -> '.join(c) for c in cycles)


def test_imports_point_down_the_layers():
    wrong = []
    for name, deps in GRAPH.items():
        for dep in deps:
            mine, theirs = _layer(name), _layer(dep)
            if theirs is None or mine == theirs:
                continue
            if mine is None:
                wrong.append(f'{name} (shared base) imports {dep}')
            elif RANK[theirs] > RANK[mine] or (RANK[theirs] == RANK[mine] and (name, dep) not in PEER_IMPORTS):
                wrong.append(f'{name} ({mine}) imports {dep} ({theirs})')
    assert not wrong, '\n'.join(sorted(wrong))


def test_nothing_outside_cli_imports_cli():
    wrong = sorted(f'{name} imports {dep}' for name, deps in GRAPH.items() for dep in deps
                   if dep.startswith('vbi_twin.cli') and not name.startswith('vbi_twin.cli'))
    assert not wrong, '\n'.join(wrong)


def test_model_imports_no_yaml_and_no_ros_and_only_ros_imports_rclpy():
    for name in MODULES:
        external = IMPORTS[name][1]
        if _layer(name) == 'model':
            assert not external & {'yaml', 'rosbags', *ROS_MODULES}, f'{name} imports {external}'
        if _layer(name) not in ('ros', 'bags', 'cli'):    # bags: rclpy only to serialise an rclpy message
            assert not external & {'rclpy', 'launch', 'launch_ros'}, f'{name} imports rclpy'


def test_the_checker_sees_function_level_and_relative_imports():
    # the graph is only as good as its parser: a relative import inside a function is an edge
    assert 'vbi_twin.scenario.modes_file' in GRAPH['vbi_twin.scenario.builder']     # `from .modes_file import ...`
    assert 'vbi_twin.model.modes' in GRAPH['vbi_twin.model.influence']
