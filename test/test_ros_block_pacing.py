"""Live pacing of the block exchange on ROS time driven by /clock (the bridge's ``use_sim_time``).

The bridge arms a one-shot timer on ROS time for the instant its next block is due (no polling). On
``/clock`` that timer fires when ``/clock`` reaches the instant, so a replayed clock paces the twin: every
block is released at or after its instant on that clock, and the crossing is still exactly the in-process
one. A ``/clock`` that stops (a replayed bag is over) holds the twin back for ``CLOCK_STOPPED_S`` at most:
the bridge's watchdog then runs the rest unpaced. Latency figures are measured in ``bench/bench_twin.py``
(performance is measured, not asserted here).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')


import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.experimental.events_executor import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

from vbi_twin.model.block_exchange import block_steps_for_latency  # noqa: E402
from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.bridge_node import CLOCK_STOPPED_S, BridgeNode  # noqa: E402
from vbi_twin.ros.conversions import time_from_ns  # noqa: E402
from vbi_twin.ros.monitor_node import MonitorNode  # noqa: E402
from vbi_twin.ros.node_support import wall_timer  # noqa: E402
from vbi_twin.ros.vehicle_node import VehicleNode  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')
CLOCK_START_NS = 1_000_000_000          # /clock starts at 1 s (ROS time 0 means "not started yet")
pytestmark = [pytest.mark.ros]


class _ClockSource(Node):
    """/clock running ``speed`` times faster than the wall clock, from 1 s, in ticks of ``tick_ns`` (0: as
    the 1 ms wall timer goes); with ``stop_after_s`` it stops that long (on /clock) after the bridge's
    crossing started."""

    def __init__(self, context, bridge: BridgeNode, speed: float, stop_after_s: float | None,
                 tick_ns: int = 0) -> None:
        super().__init__('clock_source', context=context)
        self.pub = self.create_publisher(Clock, topics.CLOCK, topics.CLOCK_QOS)
        self.bridge, self.speed, self.stop_after_s, self.tick_ns = bridge, speed, stop_after_s, int(tick_ns)
        self.wall0: float | None = None
        self.stopped = False
        self.now_ns = 0
        wall_timer(self, 0.001, self._tick)

    def _tick(self) -> None:
        if self.wall0 is None:
            self.wall0 = time.monotonic()
        ns = CLOCK_START_NS + int((time.monotonic() - self.wall0) * self.speed * 1e9)
        if self.tick_ns:
            ns -= ns % self.tick_ns
        if self.stop_after_s is not None and self.bridge.crossing_active and \
                ns > self.bridge.out_clock.epoch_ns + self.stop_after_s * 1e9:
            self.stopped = True
        if self.stopped:
            return
        self.now_ns = ns
        self.pub.publish(Clock(clock=time_from_ns(ns)))


@pytest.fixture(scope='module')
def reference():
    built = build(load_scenario(LAB))
    return built, run(built)


def _run(reference, tmp_path: Path, stop_after_s: float | None, tick_ns: int = 0):
    """A live crossing with the bridge, vehicle and monitor on the clock source's /clock, in one process."""
    built, ref = reference
    context = Context()
    rclpy.init(context=context)
    common = [Parameter('scenario', value=LAB), Parameter('session', value='pacing_test'),
              Parameter('use_sim_time', value=True)]
    nodes = []
    try:
        monitor = MonitorNode(built, parameter_overrides=common + [
            Parameter('history_path', value=str(tmp_path / 'h.npz'))], context=context)
        bridge = BridgeNode(built, parameter_overrides=common + [Parameter('realtime', value=True)], context=context)
        vehicle = VehicleNode(built, parameter_overrides=common, context=context)
        source = _ClockSource(context, bridge, speed=2.0, stop_after_s=stop_after_s, tick_ns=tick_ns)
        nodes = [monitor, bridge, vehicle, source]
        executor = EventsExecutor(context=context)
        for n in nodes:
            executor.add_node(n)
        t0 = time.monotonic()
        executor.spin_until_future_complete(monitor.done, timeout_sec=90)
        wall = time.monotonic() - t0
        executor.shutdown()
        assert monitor.done.done() and monitor.summary['complete'], monitor.summary
        assert bridge.fault is None and bridge.step == built.n_steps
        h = np.load(tmp_path / 'h.npz')
        assert np.max(np.abs(h['xi'] - ref.result.xi)) <= 1e-12 * np.max(np.abs(ref.result.xi))
        return bridge, source, wall
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.mark.timeout(180)
@pytest.mark.timing
def test_replayed_clock_paces_every_block_at_its_instant(reference, tmp_path):
    built, _ = reference
    bridge, source, wall = _run(reference, tmp_path, stop_after_s=None)
    lat = np.asarray(bridge.latencies)
    # the pacing timer fired on /clock: blocks were held for their instant and never released before it (how
    # many were held depends on the machine's load: a twin behind /clock runs the due blocks at once)
    assert lat.size > 0 and np.all(lat >= 0)
    epoch = bridge.out_clock.epoch_ns
    assert epoch >= CLOCK_START_NS                      # the crossing started on /clock
    assert source.now_ns - epoch >= built.n_steps * built.dt * 1e9 * 0.999   # and kept pace with it
    assert wall >= 0.8 * built.duration / source.speed  # at /clock's speed, not faster


@pytest.mark.timeout(180)
@pytest.mark.timing
def test_stopped_clock_holds_the_twin_back_for_a_bounded_time(reference, tmp_path):
    built, _ = reference
    bridge, source, wall = _run(reference, tmp_path, stop_after_s=0.5)
    assert source.now_ns - bridge.out_clock.epoch_ns < 0.6e9 < 0.2 * built.duration * 1e9   # /clock stopped early
    # held for CLOCK_STOPPED_S, then the rest ran unpaced (paced to the end it would need ~1 s more and, with
    # the clock stopped and no fallback, would never finish)
    assert wall < CLOCK_STOPPED_S + 20.0
    assert bridge.latencies and np.all(np.asarray(bridge.latencies) >= 0)


@pytest.mark.timeout(180)
@pytest.mark.timing      # how many blocks are paced depends on the machine's load
def test_a_coarse_clock_shortens_the_live_blocks_and_the_crossing_stays_exact(reference, tmp_path):
    """/clock in 12 ms ticks: a block is released at the first tick at or after its last step's instant, so
    its first step waits up to a tick more than its (n − 1)·dt, as on a busy machine. The bridge budgets that
    measured overhead: it shortens its blocks below the default (24 steps of 0.646 ms within 20 ms, 5 ms
    budgeted) to keep (n − 1)·dt + overhead within max_latency, and the crossing is still the in-process one
    (checked in ``_run``): blocks of any length are exact."""
    built, _ = reference
    tick_s = 0.012
    bridge, _, _ = _run(reference, tmp_path, stop_after_s=None, tick_ns=int(tick_s * 1e9))
    sizer = bridge.sizer
    assert sizer is not None and bridge.block_steps == 24
    assert len(bridge.latencies) > 20                  # paced blocks, each with its first step's delay
    # the largest overhead of the last blocks is most of a tick (the due instants fall at every phase of the
    # ticks), more than the 5 ms budgeted before any measurement ...
    assert sizer.overhead_s > 0.6 * tick_s
    # ... and the blocks were shortened to budget it
    assert sizer.shortest <= block_steps_for_latency(built.dt, 0.020, sizer.overhead_s) < bridge.block_steps
