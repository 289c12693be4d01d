"""Benchmark of what one output message costs its publisher: why the twin sends an output only while subscribed.

``publish_raw`` of a serialised 5-joint ``sensor_msgs/JointState`` (the size of ``bridge/modal_state`` on the
lab beam) in a tight loop, on three RELIABLE topics: one with no subscriber (the baseline), one with a
subscriber in this process and one with a subscriber in a child process; beside them
``get_subscription_count()``, the check ``OutputStream.wanted`` makes once per block. The cases run
interleaved, best of ``--repeats`` × ``--messages``; ratios are against the baseline of the same run. Last,
whether a publishing thread overlaps Python work in the main thread (it does not if ``publish_raw`` holds
the GIL): the wall time of both in threads against the two one after the other.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vbi_twin.ros.node_support import domain_id_from_pid  # noqa: E402

os.environ.setdefault('ROS_DOMAIN_ID', str(domain_id_from_pid()))

import rclpy  # noqa: E402
from rclpy.executors import ExternalShutdownException  # noqa: E402
from rclpy.experimental.events_executor import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from bench.timing import footer, header, time_interleaved  # noqa: E402
from vbi_twin.ros import topics  # noqa: E402


def subscriber() -> int:
    """``--subscriber``: take every message on ``remote`` until SIGINT."""
    rclpy.init()
    node = Node('bench_publish_subscriber')
    node.create_subscription(JointState, 'remote', lambda _data: None, topics.STATE_QOS, raw=True)
    print('ready', flush=True)
    with contextlib.suppress(KeyboardInterrupt, ExternalShutdownException):
        rclpy.spin(node)
    return 0


def python_work(n: int = 2_000_000) -> int:
    """Pure-Python work that needs the GIL throughout."""
    total = 0
    for i in range(n):
        total += i
    return total


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=5, help='rounds of the interleaved cases, best kept')
    parser.add_argument('--messages', type=int, default=1000, help='messages per case and round')
    parser.add_argument('--subscriber', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.subscriber:
        return subscriber()
    header('publish benchmark: one output message with no, a local and a remote subscriber')
    remote = subprocess.Popen([sys.executable, __file__, '--subscriber'], stdout=subprocess.PIPE, text=True)
    rclpy.init()
    try:
        assert remote.stdout.readline().strip() == 'ready'
        node = Node('bench_publish')
        pubs = {name: node.create_publisher(JointState, name, topics.STATE_QOS) for name in ('none', 'local', 'remote')}
        local = Node('bench_publish_local')
        local.create_subscription(JointState, 'local', lambda _data: None, topics.STATE_QOS, raw=True)
        executor = EventsExecutor()
        executor.add_node(local)
        deadline = time.monotonic() + 30
        while min(pubs[t].get_subscription_count() for t in ('local', 'remote')) == 0 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        data = serialize_message(JointState(name=[f'mode_{i}' for i in range(5)], position=[1.0] * 5,
                                            velocity=[1.0] * 5, effort=[1.0] * 5))
        n = args.messages

        def sending(topic: str):
            send = pubs[topic].handle.publish_raw
            return lambda: [send(data) for _ in range(n)]

        cases = {f'publish, {t} subscriber': sending(t) for t in ('none', 'local', 'remote')}
        cases['get_subscription_count()'] = lambda: [pubs['remote'].get_subscription_count() for _ in range(n)]
        results = time_interleaved(cases, args.repeats)
        base = results['publish, none subscriber'].best
        print(f'\n{"case":32s} {"µs per call":>12s} {"× no subscriber":>16s}')
        for name, timing in results.items():
            print(f'{name:32s} {timing.best / n * 1e6:12.1f} {timing.best / base:16.1f}')
        send_remote = sending('remote')
        t0 = time.perf_counter()
        send_remote()
        python_work()
        apart = time.perf_counter() - t0
        thread = threading.Thread(target=send_remote)
        t0 = time.perf_counter()
        thread.start()
        python_work()
        thread.join()
        together = time.perf_counter() - t0
        print(f'\nremote publishing in a thread beside Python work: {together:.3f} s, one after the other '
              f'{apart:.3f} s (ratio {together / apart:.2f}; 0.5 would be full overlap)')
    finally:
        remote.send_signal(2)
        remote.wait(timeout=30)
        rclpy.try_shutdown()
    footer()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
