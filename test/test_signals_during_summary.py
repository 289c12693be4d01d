"""A stop signal during slow end-of-run work (the monitor's summary and plot) stops it at once
(node_support.interruptible), so exit code, summary and message agree within a second (issue 23 item 5)."""

from __future__ import annotations

import os
import signal
import time

import pytest

pytest.importorskip('rclpy')

from vbi_twin.ros.node_support import Interrupted, StopSignals, interruptible  # noqa: E402


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_slow_work_interrupts_it_within_a_second(signum):
    with StopSignals() as stop:
        t0 = time.monotonic()
        with pytest.raises(Interrupted) as caught, interruptible():
            os.kill(os.getpid(), signum)
            while time.monotonic() - t0 < 5.0:     # stands for a 3–5 s plot
                sum(range(1000))
        assert time.monotonic() - t0 < 1.0
        assert caught.value.signum == signum and stop.received == signum


def test_a_signal_before_the_block_interrupts_at_its_start():
    with StopSignals():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
        entered = False
        with pytest.raises(Interrupted), interruptible():
            entered = True
        assert not entered


def test_outside_the_handlers_nothing_changes():
    with interruptible():
        done = True
    assert done
