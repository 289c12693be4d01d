"""Property test: random damage to scenario files never gives a traceback, exit 1, a silent number or a hang.

Seeded mutations of two small scenarios (a value set to an extreme or wrong type, a key dropped or
invented, a list item repeated, the YAML text cut, duplicated, nested or aliased) are fed to
``vbi-twin validate`` (which builds) and to ``vbi-twin simulate --json``. Allowed outcomes:

- exit 2 with exactly one ``error: <field>: ...`` line on stderr (``validate``: one per problem) and
  nothing on stdout, or
- exit 0 with one JSON object whose DAF and peaks are finite (or null with a warning on stderr),

and ``validate`` and ``simulate`` agree: ``validate`` saying ok means ``simulate`` succeeds.
Floating-point warnings from numpy (overflow, invalid value) fail the case: they mean a number was
computed from garbage. Each case has a time limit (a hang fails it).
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import random
import signal
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from vbi_twin.cli import main

CASES = 240
SEED = 20261215
CASE_TIMEOUT_S = 30
MAX_RUN_STEPS = 200_000     # accepted scenarios longer than this are validated, not run

SMALL_BEAM: dict[str, Any] = {
    'name': 'fuzz_beam',
    'bridge': {'type': 'beam', 'spans': [12.0], 'elements_per_span': 8,
               'section': {'E': 3.0e10, 'A': 1.5, 'I': 0.4, 'rho': 2500.0, 'width': 4.0},
               'supports': ['pinned', 'roller']},
    'modes': {'count': 4, 'selection': 'mps', 'threshold': 0.99, 'damping': {'type': 'modal', 'ratios': 0.02}},
    'vehicles': [{'type': 'sprung_mass', 'name': 'truck', 'mass': 8000.0, 'k': 2.0e6, 'c': 1.0e4, 'speed': 20.0,
                  'y': 0.5}],
    'road': {'type': 'iso8608', 'class': 'B', 'seed': 3},
    'simulation': {'steps_per_period': 10, 'duration': 'auto'},
    'sensors': [{'name': 'midspan', 'x': 6.0}, {'name': 'quarter', 'x': 3.0, 'y': 1.0}],
    'daf': {'x': 6.0},
}
HALF_CAR: dict[str, Any] = {
    'name': 'fuzz_half_car',
    'bridge': {'type': 'beam', 'spans': [8.0, 8.0], 'elements_per_span': [6, 6],
               'section': {'E': 2.0e11, 'A': 0.05, 'I': 0.004, 'rho': 7850.0, 'width': 3.0},
               'supports': ['pinned', {'kind': 'rotational_spring', 'k_rot': 1.0e8}, 'roller'], 'torsion': False},
    'modes': {'count': 5, 'selection': 'all', 'damping': {'type': 'rayleigh', 'ratios': [0.01, 0.02]}},
    'vehicles': [{'type': 'half_car_massless', 'mass': 4000.0, 'pitch_inertia': 6000.0, 'k_rear': 1.0e6,
                  'k_front': 8.0e5, 'a_rear': 1.5, 'a_front': 1.2, 'c_rear': 5.0e3, 'c_front': 4.0e3,
                  'speed': 15.0}],
    'simulation': {'dt': 2.0e-3},
    'sensors': [{'name': 'midspan', 'x': 4.0}],
}
BASES = (SMALL_BEAM, HALF_CAR)

EXTREMES: tuple[Any, ...] = (
    0, -1, 1e-300, 1e300, 1e308, -1e308, 1e9, 1e-9, 10, 0.5, 2**64, 'abc', '1e999', 'nan', '-inf', True, None,
    [], {}, [1, 2], {'a': 1}, '', 'auto',
)
UNKNOWN_KEYS = ('speedd', 'Type', 'extra', 'E_', '1', 'dt ', 'damping')


class CaseTimeoutError(Exception):
    """A case ran past CASE_TIMEOUT_S."""


@contextlib.contextmanager
def time_limit(seconds: int) -> Iterator[None]:
    def expire(signum, frame):
        raise CaseTimeoutError(f'no result within {seconds} s')
    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _leaves(node: Any, path: tuple = ()) -> list[tuple]:
    """Paths to every value inside a scenario mapping (mappings and lists descended into)."""
    out = [path] if path else []
    if isinstance(node, dict):
        for key, value in node.items():
            out += _leaves(value, path + (key,))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            out += _leaves(value, path + (i,))
    return out


def _parent(data: Any, path: tuple) -> Any:
    for part in path[:-1]:
        data = data[part]
    return data


def mutate_mapping(rng: random.Random, data: dict[str, Any]) -> dict[str, Any]:
    """One or two random structural or value changes."""
    data = copy.deepcopy(data)
    for _ in range(rng.choice((1, 1, 2))):
        paths = _leaves(data)
        path = rng.choice(paths)
        parent = _parent(data, path)
        op = rng.random()
        value = parent[path[-1]]
        if op < 0.3 and isinstance(value, float):
            parent[path[-1]] = value * 10 ** rng.uniform(-4, 4)     # legal but far from the base
        elif op < 0.6:
            parent[path[-1]] = copy.deepcopy(rng.choice(EXTREMES))
        elif op < 0.75 and isinstance(parent, dict):
            del parent[path[-1]]
        elif op < 0.85 and isinstance(parent, dict):
            parent[rng.choice(UNKNOWN_KEYS)] = rng.choice(EXTREMES[:8])
        elif isinstance(parent, list):
            parent.append(copy.deepcopy(parent[path[-1]]))      # e.g. a repeated sensor or vehicle
        else:
            parent[path[-1]] = [copy.deepcopy(parent[path[-1]])]
    return data


def mutate_text(rng: random.Random, text: str) -> str:
    """Damage at the YAML level: cut, repeated line, deep nesting, alias bomb, flipped character."""
    lines = text.splitlines(keepends=True)
    op = rng.randrange(5)
    if op == 0:
        return text[:rng.randrange(1, len(text))]
    if op == 1:
        i = rng.randrange(len(lines))
        return ''.join(lines[:i + 1] + [lines[i]] + lines[i + 1:])
    if op == 2:
        depth = rng.choice((60, 500, 5000))
        return text + f'description: {"[" * depth}{"]" * depth}\n'
    if op == 3:
        bomb = ['description:\n', '  l0: &l0 [a, a, a, a, a, a, a, a, a]\n']
        bomb += [f'  l{k}: &l{k} [{", ".join([f"*l{k - 1}"] * 9)}]\n' for k in range(1, 8)]
        return text + ''.join(bomb)
    i = rng.randrange(len(text))
    return text[:i] + rng.choice(':{}[]-&*!|>"\'#%@ \t\n0') + text[i + 1:]


def cli(*argv: str) -> tuple[int, str, str, list[str]]:
    """Exit code, stdout, stderr and numpy floating-point warnings of one in-process command."""
    out, err = io.StringIO(), io.StringIO()
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(out), \
            contextlib.redirect_stderr(err), time_limit(CASE_TIMEOUT_S):
        warnings.simplefilter('always')
        code = main(list(argv))
    numeric = [str(w.message) for w in caught if 'encountered' in str(w.message)]
    for w in caught:
        if 'encountered' not in str(w.message):
            err.write(f'warning: {w.message}\n')
    return code, out.getvalue(), err.getvalue(), numeric


def check_refusal(code: int, out: str, err: str, one_line: bool = True) -> None:
    """Exit 2, nothing on stdout, no traceback, the stderr ending in ``error: <field>: <message>`` lines
    (exactly one unless ``one_line`` is False: ``validate`` lists every problem it finds); progress
    lines before them are allowed."""
    lines = err.splitlines()
    errors = [line for line in lines if line.startswith('error: ')]
    assert code == 2, f'exit {code}: {err[-400:]}'
    assert out == '' and 'Traceback' not in err, err[-400:]
    assert errors and lines[-len(errors):] == errors, err[-400:]
    assert all(line.count(':') >= 2 for line in errors), err[-400:]
    assert len(errors) == 1 or not one_line, err[-400:]


def check_validate_refusal(code: int, out: str, err: str) -> None:
    """``validate --json`` refusing: the error lines, and on stdout (when the file could be read) the
    same problems as JSON."""
    problems = json.loads(out)['problems'] if out else None
    check_refusal(code, '', err, one_line=False)
    if problems is not None:
        errors = [line for line in err.splitlines() if line.startswith('error: ')]
        assert [f'error: {p["field"]}: {p["message"]}' for p in problems] == errors, (problems, errors)


def check_result(out: str, err: str) -> None:
    summary = json.loads(out)
    for key in ('daf', 'max_dynamic_m', 'max_static_m'):
        value = summary[key]
        if value is None:
            assert 'warning' in err, f'{key} is null with no warning'
        else:
            assert math.isfinite(value) and value >= 0, (key, value)
    assert summary['max_static_m'] is None or summary['max_static_m'] > 0


def cases() -> Iterator[tuple[int, str]]:
    rng = random.Random(SEED)
    for i in range(CASES):
        base = BASES[i % len(BASES)]
        if rng.random() < 0.75:
            text = yaml.safe_dump(mutate_mapping(rng, base), sort_keys=False)
        else:
            text = mutate_text(rng, yaml.safe_dump(base, sort_keys=False))
        yield i, text


@pytest.mark.slow
def test_unmutated_bases_run(tmp_path):
    for base in BASES:
        path = tmp_path / f'{base["name"]}.yaml'
        path.write_text(yaml.safe_dump(base, sort_keys=False))
        code, out, err, numeric = cli('simulate', str(path), '--json')
        assert code == 0 and not numeric, err
        check_result(out, err)


def check_case(path: Path) -> str:
    """Run ``validate`` and ``simulate`` on one scenario file and check the outcomes agree and are
    allowed (AssertionError or CaseTimeoutError if not); returns 'refused', 'ran' or 'long'."""
    code, out, err, numeric = cli('validate', str(path), '--json')
    assert not numeric, f'numpy warnings {numeric}'
    if code != 0:
        check_validate_refusal(code, out, err)
    elif json.loads(out)['n_steps'] > MAX_RUN_STEPS:
        return 'long'                       # legal but slow: the input checks are what is tested
    code_run, out, err, numeric = cli('simulate', str(path), '--json')
    assert not numeric, f'numpy warnings {numeric}'
    if code != 0:
        check_refusal(code_run, out, err)
        return 'refused'
    assert code_run == 0, f'validate said ok, simulate exit {code_run}: {err[-400:]}'
    check_result(out, err)
    return 'ran'


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_random_scenario_damage_gives_a_result_or_one_line(tmp_path):
    outcomes = {'refused': 0, 'ran': 0, 'long': 0}
    failures: list[str] = []
    for i, text in cases():
        path = tmp_path / f'case_{i}.yaml'
        path.write_text(text)
        try:
            outcomes[check_case(path)] += 1
        except (AssertionError, CaseTimeoutError) as exc:
            failures.append(f'case {i}: {exc}\n--- scenario ---\n{text[:1500]}')
    assert not failures, f'{len(failures)} of {CASES} cases failed:\n\n' + '\n\n'.join(failures[:5])
    # the mutations exercise both outcomes
    assert outcomes['refused'] > CASES // 4 and outcomes['ran'] > CASES // 20, outcomes
