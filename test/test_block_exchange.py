"""Block exchange (N coupled steps per round trip) against the fused in-process kernel, without ROS.

The bridge and vehicle halves run a whole crossing block by block through their public API; the
modal history must be the one ``simulate`` computes: bit for bit with one step per block, to round-off
for longer blocks (including one that does not divide the step count). The factored block flexibility
is checked against the deck's actual response to arbitrary loads stepped one at a time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vbi_twin.errors import FieldError
from vbi_twin.model.block_exchange import BlockBridge, BlockVehicle, LiveBlockSizer, block_steps_for_latency
from vbi_twin.model.coupling import BridgeStepper, VehicleStepper
from vbi_twin.ros.twin_model import contact_points_block
from vbi_twin.scenario import build, load_scenario, run

ROOT = Path(__file__).resolve().parents[1]
CASES = ['lab_beam.yaml', 'lin_trethewey_1990_damped.yaml', 'three_span_imported.yaml']


@pytest.fixture(scope='module', params=CASES)
def case(request):
    built = build(load_scenario(str(ROOT / 'config' / request.param)))
    return built, run(built).result


def _halves(built, n_block: int):
    sim = built.scenario.simulation
    bridge = BridgeStepper(built.bridge, built.dt)
    vehicle = VehicleStepper(built.traffic.combined, built.dt, method=sim.method, tol=sim.tol,
                             max_iter=sim.max_iter, relax=sim.relax)
    return (bridge, vehicle, BlockBridge(bridge, n_block),
            BlockVehicle(vehicle, built.dt, method=sim.method, tol=sim.tol, max_iter=sim.max_iter, relax=sim.relax))


def _crossing(built, n_block: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Modal history (nt, m), contact loads (nt, nc) and the number of round trips of a block-exchange run."""
    bridge, vehicle, bb, bv = _halves(built, n_block)
    nt = built.n_steps
    pts = contact_points_block(built.traffic, np.arange(nt + 1) * built.dt)
    X, Y, S, R, RD = (np.array([getattr(p, a) for p in pts]) for a in ('x', 'y', 'speed', 'r', 'rd'))
    q0 = vehicle.initialize(R[0], RD[0])
    bridge.initialize(X[0], Y[0], q0)
    xi, loads, trips, k = [bridge.xi[None].copy()], [q0[None]], 0, 0
    while k < nt:
        sl = slice(k + 1, k + 1 + min(n_block, nt - k))
        pred = bb.predict(X[sl], Y[sl], S[sl])
        sol = bv.solve(pred, R[sl], RD[sl])
        xi.append(bb.commit(pred, sol.Q).xi)
        loads.append(sol.Q)
        k, trips = pred.last_step, trips + 1
        assert bridge.step == vehicle.step == k
    return np.vstack(xi), np.vstack(loads), trips


@pytest.mark.slow
def test_one_step_blocks_are_the_fused_kernel_bit_for_bit(case):
    built, ref = case
    xi, q, trips = _crossing(built, 1)
    assert trips == built.n_steps
    assert np.array_equal(xi, ref.xi) and np.array_equal(q, ref.contact_force)


@pytest.mark.slow
@pytest.mark.parametrize('n_block', [2, 7, 24, 100])
def test_blocks_equal_the_fused_kernel_to_round_off(case, n_block):
    built, ref = case
    assert all(built.n_steps % n for n in (7, 24, 100))      # blocks that do not divide the crossing
    xi, q, trips = _crossing(built, n_block)
    assert trips == -(-built.n_steps // n_block)
    assert np.max(np.abs(xi - ref.xi)) <= 1e-12 * np.max(np.abs(ref.xi))
    assert np.max(np.abs(q - ref.contact_force)) <= 1e-12 * np.max(np.abs(ref.contact_force))
    # the first step of every block sees exactly the fused kernel's deck: bit-identical there
    assert np.array_equal(xi[1], ref.xi[1])


def test_factored_block_flexibility_is_the_decks_response_to_any_loads(case):
    """w = w_free − A·Q over a block, for random loads stepped through the bridge one step at a time."""
    built, _ = case
    bridge, _, bb, _ = _halves(built, 12)
    pts = contact_points_block(built.traffic, np.arange(60, 73) * built.dt)
    X, Y, S = (np.array([getattr(p, a) for p in pts]) for a in ('x', 'y', 'speed'))
    rng = np.random.default_rng(3)
    bridge.initialize(X[0], Y[0], rng.uniform(100, 1000, X.shape[1]))
    for _ in range(5):                               # a deck already vibrating
        bridge.predict(X[0], Y[0], S[0])
        bridge.commit(rng.uniform(100, 1000, X.shape[1]))
    bridge.step = 0
    pred = bb.predict(X[1:], Y[1:], S[1:])
    Aw, Av = pred.flexibility()
    Q = rng.uniform(-500, 2000, X[1:].shape)
    w, wd = [], []
    for j in range(12):
        p = bridge.predict(X[1 + j], Y[1 + j], S[1 + j])
        w.append(p.w_free - p.A_w @ Q[j])
        wd.append(p.wd_free - p.A_v @ Q[j])
        bridge.commit(Q[j])
    w_block = pred.w_free.ravel() - Aw @ Q.ravel()
    wd_block = pred.wd_free.ravel() - Av @ Q.ravel()
    assert np.allclose(w_block, np.ravel(w), rtol=0, atol=1e-12 * np.max(np.abs(w)))
    assert np.allclose(wd_block, np.ravel(wd), rtol=0, atol=1e-12 * np.max(np.abs(wd)))
    assert np.count_nonzero(np.triu(Aw, X.shape[1])) == 0    # block lower-triangular


def test_block_size_from_the_latency_bound():
    dt = 0.02 / 31                                   # lab-beam-like step
    n = block_steps_for_latency(dt, 0.02)
    assert (n - 1) * dt + 0.005 <= 0.02 < n * dt + 0.005
    assert block_steps_for_latency(0.01, 0.001) == 1
    with pytest.raises(FieldError, match='max_latency'):
        block_steps_for_latency(dt, float('nan'))


def test_live_block_sizer_keeps_the_latency_within_the_bound_under_a_measured_overhead():
    """The live block follows the measured overhead (first-step delay beyond (n − 1)·dt): before any
    measurement it is the default block; a busy spell shortens the next block to the largest n with
    (n − 1)·dt + overhead ≤ max_latency; it grows back once the spell has left the window, never past the
    default, never below 1."""
    dt, bound = 0.02 / 31, 0.02
    default = block_steps_for_latency(dt, bound)
    sizer = LiveBlockSizer(dt, bound, default, window=8)
    assert sizer.steps() == default and sizer.overhead_s == 0.005
    for _ in range(8):                                   # a quiet machine: 2 ms round trips
        sizer.record(default, (default - 1) * dt + 0.002)
    assert sizer.steps() == default                      # room for 28 steps, but never past the default
    sizer.record(default, (default - 1) * dt + 0.009)    # one block 9 ms late beyond its wait
    n = sizer.steps()
    assert (n - 1) * dt + 0.009 <= bound < n * dt + 0.009 and n < default
    assert sizer.overhead_s == pytest.approx(0.009)
    for _ in range(7):                                   # still inside the window: still budgeted
        sizer.record(n, (n - 1) * dt + 0.002)
        assert sizer.steps() == n
    sizer.record(n, (n - 1) * dt + 0.002)                # the spell has left the window
    assert sizer.steps() == default and sizer.shortest == n
    sizer.record(default, float('nan'))                  # not a measurement
    sizer.record(default, 0.5)                           # a stall longer than the bound
    assert sizer.steps() == 1
    for field, args in (('max_latency', (dt, -1.0, 4)), ('block_steps', (dt, bound, 0)),
                        ('window', (dt, bound, 4, 0.005, 0)), ('dt', (0.0, bound, 4))):
        with pytest.raises(FieldError, match=field):
            LiveBlockSizer(*args)


@pytest.mark.slow
def test_free_vibration_jump_equals_stepping(case):
    """advance_free (T^n by squaring) is the deck stepped freely n times, from a loaded, vibrating state."""
    from vbi_twin.model.block_exchange import advance_free

    built, ref = case
    a, b = BridgeStepper(built.bridge, built.dt), BridgeStepper(built.bridge, built.dt)
    for st in (a, b):
        st.xi, st.xi_dot, st.p = ref.xi[400].copy(), ref.xi_dot[400].copy(), ref.xi_ddot[400] * 0 + 1e-3
    for _ in range(1000):
        a.free_step()
    advance_free(b, 1000)
    assert a.step == b.step == 1000
    assert np.allclose(b.xi, a.xi, rtol=0, atol=1e-11 * np.max(np.abs(a.xi)))
    assert np.allclose(b.xi_dot, a.xi_dot, rtol=0, atol=1e-11 * np.max(np.abs(a.xi_dot)))
