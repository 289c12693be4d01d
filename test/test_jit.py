"""The kernels give the same numbers bit for bit compiled (numba) and interpreted (their Python source).

A small run is interpreted and a large one compiled (``vbi_twin.model.jit.plan``), and a scenario's
``simulate`` and its ROS nodes may decide differently (a test process has numba loaded already): the
bit-identity tests between them hold only because both ways agree exactly. Checked here on every
shipped scenario for the fused loop, and on the lab beam for the steppers and the block exchange.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.model import jit
from vbi_twin.model.coupling import simulate
from vbi_twin.scenario import build, load_scenario
from vbi_twin.warmup import exchange

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted(p.name for p in (ROOT / 'config').glob('*.yaml') if not p.name.endswith('.params.yaml'))
FIELDS = ('xi', 'xi_dot', 'xi_ddot', 'vehicle_d', 'vehicle_v', 'contact_force', 'contact_deck_w', 'iterations')
MAX_STEPS = 1500      # interpreted steps per scenario (the first ones of the crossing: entry, lift-off, roads)


def _both_ways(fn):
    with jit.way(False):
        interpreted = fn()
    with jit.way(True):
        compiled = fn()
    return interpreted, compiled


@pytest.mark.slow
@pytest.mark.parametrize('name', SCENARIOS)
def test_fused_loop_is_the_same_both_ways(name):
    built = build(load_scenario(ROOT / 'config' / name))
    sim = built.scenario.simulation
    duration = min(built.duration, MAX_STEPS * built.dt)
    interpreted, compiled = _both_ways(lambda: simulate(built.bridge, built.traffic, built.dt, duration,
                                                        method=sim.method, tol=sim.tol, max_iter=sim.max_iter,
                                                        relax=sim.relax))
    assert np.any(interpreted.on_deck)
    for field in FIELDS:
        np.testing.assert_array_equal(getattr(interpreted, field), getattr(compiled, field), err_msg=field)


@pytest.mark.slow
@pytest.mark.parametrize('name', ['lab_beam.yaml', 'lin_trethewey_1990_undamped.yaml'])
def test_mode_shape_interpolation_array_form_is_the_loop(name):
    """The interpreted way's array form of the interpolation gives the compiled loop's numbers bit for bit."""
    shapes = build(load_scenario(ROOT / 'config' / name)).all_modes.shapes
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-0.1, shapes.length + 0.1, 5000), shapes.node_x, [np.nan]])
    y = rng.uniform(-0.2, 0.2, x.size)
    for values in (shapes.values, shapes.slopes):
        interpreted, compiled = _both_ways(lambda: values(x, y))
        np.testing.assert_array_equal(interpreted, compiled)
        assert np.all(compiled[(x < 0) | (x > shapes.length)] == 0.0) and np.isnan(compiled[-1]).all()


def test_peak_refinement_array_form_is_the_loop():
    """The interpreted way's array form of the Hermite peak refinement gives the loop's peaks bit for bit."""
    from vbi_twin.model.response import refined_peak_abs

    rng = np.random.default_rng(5)
    t = np.arange(3000) * 1e-3
    freq = rng.uniform(5, 80, 12)
    w, wd = np.sin(t[:, None] * freq + 1.0), freq * np.cos(t[:, None] * freq + 1.0)
    w[:, 0], wd[:, 0] = 0.0, 0.0                         # a column that never moves
    for rows in (slice(None), slice(0, 1), slice(0, 2)):
        interpreted, compiled = _both_ways(lambda: refined_peak_abs(t[rows], w[rows], wd[rows]))
        np.testing.assert_array_equal(interpreted, compiled)
    assert np.all(compiled[1:] > np.abs(w[:2, 1:]).max(axis=0) - 1e-12)


@pytest.mark.slow
@pytest.mark.parametrize('block', [0, 7])
def test_exchange_is_the_same_both_ways(block):
    built = build(load_scenario(ROOT / 'config' / 'lab_beam.yaml'))
    n_steps = 400
    x, _, _ = built.traffic.contact_kinematics(np.arange(n_steps + 1) * built.dt)
    assert built.bridge.shapes.on_deck(x.ravel()).any()     # wheels on the deck for part of the steps
    (q_i, xi_i), (q_c, xi_c) = _both_ways(lambda: exchange(built, block, n_steps))
    np.testing.assert_array_equal(q_i, q_c)
    np.testing.assert_array_equal(xi_i, xi_c)


@pytest.mark.subprocess
def test_a_small_run_does_not_load_numba_and_a_large_one_does():
    probe = ('import sys\nfrom vbi_twin.model import jit\n'
             'small = jit.plan(jit.crossing_work(1843, 2, 10, 4))\nloaded = "numba" in sys.modules\n'
             'large = jit.plan(jit.crossing_work(6938, 4, 5, 6))\nprint(small, loaded, large, jit.plan(0.0))')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get('PYTHONPATH')])))
    env.pop(jit.ENV, None)
    out = subprocess.run([sys.executable, '-c', probe], env=env, capture_output=True, text=True, timeout=120,
                         check=True).stdout.split()
    assert out == ['False', 'False', 'True', 'True']   # small: Python; large: compiled, and it stays so


def test_a_small_crossing_in_long_blocks_is_compiled():
    """The block exchange's forward substitution is quadratic in the block: the half vehicle's 1843 steps are
    Python-sized step by step, not in the 1501-step blocks of its 1e-5 s step within 20 ms (9 s interpreted)."""
    from vbi_twin.model.block_exchange import exchange_work
    step_by_step, one_step_blocks = jit.crossing_work(1843, 2, 10, 4), exchange_work(1843, 1, 2, 10, 4)
    assert one_step_blocks == step_by_step < jit.PYTHON_WORK_LIMIT
    assert exchange_work(1843, 1501, 2, 10, 4) == step_by_step + 1843 * 1500 * 10 > jit.PYTHON_WORK_LIMIT
