"""Pieces every twin node shares: phases, diagnostics levels and statuses, rejection counting, the
start-up peer wait, signal handling and ``main()``.

No physics here; see ``bridge_node``, ``vehicle_node``, ``monitor_node``.
"""

from __future__ import annotations

import contextlib
import enum
import os
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from types import FrameType

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from vbi_twin.errors import FieldError

from . import topics
from .conversions import REJECT_REASONS, OtherSessionError, RejectedMessageError, read_crossing_start
from .exit_codes import (  # noqa: F401  (re-exported)
    EXIT_BAD_INPUT,
    EXIT_FAILURE,
    EXIT_OK,
    domain_id_from_pid,
    exit_code_for_signal,
    signal_name,
)

SPIN_SLICE_S = 0.2            # longest wall time between two checks for a stop signal, s
ACK_TIMEOUT_S = 1.0           # wall s a finished twin waits, in all, for its last messages to be acknowledged
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Level(enum.IntEnum):
    """``diagnostic_msgs/DiagnosticStatus`` levels."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


OK, WARN, ERROR, STALE = Level.OK, Level.WARN, Level.ERROR, Level.STALE


def level_for(value: float, warn: float, error: float) -> Level:
    """ERROR at or above ``error``, WARN at or above ``warn``, else OK (NaN: OK)."""
    return ERROR if value >= error else WARN if value >= warn else OK


def level_byte(level: int) -> bytes:
    """DiagnosticStatus.level is a ``byte`` field: rclpy wants a one-byte bytes object."""
    return bytes([int(level)])


def level_int(level: bytes | int) -> int:
    """Integer value of a DiagnosticStatus.level as received."""
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


class Phase(enum.StrEnum):
    """Life of a twin node: wait for its peers, run the lock-step, (bridge: free vibration after the
    vehicle is lost; vehicle: after its last loads, until the bridge ends the run or starts the next crossing),
    done."""

    WAITING_PEERS = 'waiting_peers'
    RUNNING = 'running'
    FREE = 'free'
    FINISHING = 'finishing'
    DONE = 'done'


def status(name: str, level: int, message: str, values: dict[str, object], hardware_id: str = '') -> DiagnosticStatus:
    """A DiagnosticStatus with key-values rendered as strings."""
    return DiagnosticStatus(level=level_byte(level), name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])


def diagnostic_array(stamp, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
    """DiagnosticArray stamped with simulation time."""
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = list(statuses)
    return msg


class RejectionCounter:
    """Rejected-message counts per topic and reason (NaN/inf, wheel count, stale stamp, ...)."""

    def __init__(self) -> None:
        self.counts: Counter[tuple[str, str]] = Counter()

    def add(self, topic: str, reason: str) -> None:
        self.counts[(topic, reason)] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        """``{'<topic>:<reason>': n}`` plus per-reason totals ``rejected_<reason>``."""
        out: dict[str, int] = {'rejected_total': self.total}
        for reason in REJECT_REASONS:
            n = sum(v for (_, r), v in self.counts.items() if r == reason)
            if n:
                out[f'rejected_{reason}'] = n
        for (topic, reason), n in sorted(self.counts.items()):
            out[f'rejected[{topic}:{reason}]'] = n
        return out


def awaited_topics(node: Node, names: Sequence[str]) -> list[str]:
    """The ``await_subscribers`` entries as fully qualified topic names; FieldError naming the node's parameter
    if one is not a topic name."""
    out = []
    for name in names:
        try:
            out.append(node.resolve_topic_name(str(name)))
        except Exception as exc:  # noqa: BLE001 - rcl says why in its own exception types
            raise FieldError(f'{node.get_name()}.await_subscribers', f'{str(name)!r} is not a valid ROS topic '
                             f'name: {str(exc).splitlines()[0]}') from None
    return out


def missing_subscribers(node: Node, awaited: Sequence[str], others: bool) -> list[str]:
    """The ``awaited`` topics (fully qualified) without a subscriber yet: on one of the node's own publishers,
    without a matched subscription (only a matched one is sent to); with ``others``, the rest without one in the
    graph."""
    own = {pub.topic_name: pub for pub in node.publishers}
    missing = []
    for topic in awaited:
        pub = own.get(topic)
        if pub is not None:
            subscribed = pub.get_subscription_count() > 0
        else:
            subscribed = not others or node.count_subscribers(topic) > 0
        if not subscribed:
            missing.append(f'no subscriber on {topic}')
    return missing


def missing_peers(node: Node, publishers: Sequence[tuple[str, str]] = (),
                  subscribers: Sequence[tuple[object, str]] = ()) -> list[str]:
    """What is still missing of a twin node's peers, one line each: ``publishers`` are (topic, peer node name)
    pairs, the peer node of this node's namespace publishing on the topic; ``subscribers`` are (publisher,
    peer node name) pairs, the peer subscribed to this node's publisher and matched, as every subscription of
    the topic the graph shows is (so step 0 reaches it).

    By node name, not by count: a bag recorder or a monitoring stack subscribed to ``bridge/state_batch``
    made a bridge across processes start without its monitor, which then missed the whole crossing."""
    ns = node.get_namespace()

    def present(endpoints, peer: str) -> bool:
        return any(e.node_name == peer and e.node_namespace == ns for e in endpoints)

    missing = []
    for topic, peer in publishers:
        if not present(node.get_publishers_info_by_topic(topic), peer):
            missing.append(f'no {peer} publishing on {topic}')
    for pub, peer in subscribers:
        endpoints = node.get_subscriptions_info_by_topic(pub.topic_name)
        if not present(endpoints, peer) or pub.get_subscription_count() < len(endpoints):
            missing.append(f'no {peer} subscribed to {pub.topic_name}')
    return missing


class TwinNodeMixin:
    """What the twin nodes share: completion future, fault, phase, rejections, interruption, exit code.

    ``done`` resolves when the node has finished; ``fault`` (one line) makes the exit code 1 and a stop
    signal (:meth:`interrupt`) makes it 128 + the signal number.
    """

    done: Future
    fault: str | None
    phase: Phase
    rejected: RejectionCounter
    stop_signal: int | None
    start_wall: float
    run_start_wall: float | None

    def _init_twin(self) -> None:
        self.done = Future()
        self.fault = None
        self.phase = Phase.WAITING_PEERS
        self.rejected = RejectionCounter()
        self.stop_signal = None
        self.start_wall = time.monotonic()
        self.run_start_wall = None

    def running_s(self) -> float:
        """Steady-clock seconds since the node began running (its peers present), or since it started."""
        return time.monotonic() - (self.run_start_wall or self.start_wall)

    def _init_exchange(self, built) -> None:
        """Step clock and wheel names shared by the bridge and vehicle nodes (their wire: ``BlockWire``)."""
        from .conversions import StepClock
        from .twin_model import wheel_names

        self.built = built
        self.clock = StepClock(built.dt)
        self.last_step = built.n_steps
        self.wheels = list(wheel_names(built.traffic))
        self.n_wheels = len(self.wheels)
        self.other_session = 0

    def reject(self, topic: str, exc: RejectedMessageError) -> None:
        """Count a rejected message (per topic and reason) and log it, throttled; the state is untouched."""
        self.rejected.add(topic, exc.reason)
        self.get_logger().warning(f'rejected {topic}: {exc}', throttle_duration_sec=1.0)

    def crossing_started(self, msg) -> int | None:
        """The event index of a ``bridge/crossing_start`` that starts a crossing of this twin's session (any,
        with ``session`` empty); None for another session's, the end of the run (event < 0) or a malformed
        message (rejected and counted)."""
        session = str(self.values['session'])
        if session and msg.header.frame_id != session:
            return None
        try:
            event, _ = read_crossing_start(msg)
        except RejectedMessageError as exc:
            self.reject(topics.CROSSING_START, exc)
            return None
        return event if event >= 0 else None

    def ignore(self, topic: str, exc: OtherSessionError) -> None:
        """Count a lock-step message of another twin session (never taken) and log it, throttled."""
        self.other_session += 1
        self.get_logger().warning(f'ignored {topic}: {exc} (this twin is {self.values["session"]!r})',
                                  throttle_duration_sec=5.0)

    def await_peers(self, missing: Sequence[str], peers: str, hint: str, start: Callable[[], None]) -> None:
        """In phase WAITING_PEERS: start (``start()``) once nothing is ``missing``; after ``peer_timeout``
        wall seconds give up with a one-line fault naming what is missing and ``hint``."""
        now = time.monotonic()
        timeout = float(self.values['peer_timeout'])
        if not missing:
            self.phase = Phase.RUNNING
            self.run_start_wall = now
            self.get_logger().info(f'{peers} present after {now - self.start_wall:.2f} s; starting')
            start()
        elif now - self.start_wall > timeout:
            msg = f'waited {timeout:g} s for {peers}: {", ".join(missing)}; {hint} or raise peer_timeout'
            self.get_logger().error(msg)
            self.phase = Phase.DONE
            self.finish(msg)

    def publish_node_status(self, step: int, values: dict[str, object]) -> None:
        """``<namespace>/<node>`` on /diagnostics: ERROR with the fault, WARN after rejections, else OK."""
        level, message = OK, str(self.phase)
        ignored = getattr(self, 'other_session', 0)
        if self.rejected.total or ignored:
            level, message = WARN, f'{self.phase}; {self.rejected.total} input messages rejected' + (
                f', {ignored} of another session ignored' if ignored else '')
        if self.fault:
            level, message = ERROR, self.fault
        values = {'phase': str(self.phase), 'step': step, **values, **self.rejected.as_dict(),
                  **({'ignored_other_session': ignored} if hasattr(self, 'other_session') else {})}
        self.pub_diag.publish(diagnostic_array(self.diagnostics_stamp(step), [
            status(self.status_name(self.get_name()), level, message, values, hardware_id=self.twin_id)]))

    def diagnostics_stamp(self, step: int):
        """Stamp of a /diagnostics message in the twin's time: the crossing's step ``step`` (``k·dt`` in a
        co-simulation, ``t0 + k·dt`` live), or, live before the first crossing has started (its epoch still
        0), ROS time now: a live twin never stamps 1970."""
        from .conversions import time_from_ns

        clock = getattr(self, 'out_clock', self.clock)
        live = bool(getattr(self, 'live', False)) or bool(self.values.get('trigger'))
        if live and clock.epoch_ns == 0:
            return time_from_ns(int(self.get_clock().now().nanoseconds))
        return clock.stamp(step)

    def status_name(self, what: str) -> str:
        """A /diagnostics status name carrying the twin's namespace, ``<namespace>/<what>`` (``lab_beam/monitor:
        DAF``), so two twins never collide in an aggregator; ``vbi_twin/<what>`` at the root namespace."""
        return f'{self.get_namespace().strip("/") or "vbi_twin"}/{what}'

    @property
    def twin_id(self) -> str:
        """``hardware_id`` of this twin's diagnostics: its namespace, or the scenario name at the root."""
        namespace = self.get_namespace()
        return namespace if namespace != '/' else self.built.scenario.name

    def deliver_last_messages(self, deadline: float) -> bool:
        """Wait until every subscriber of ``final_publishers`` (an attribute, default none) has acknowledged the
        node's last messages, or the steady clock reaches ``deadline`` (``time.monotonic()``); true if all were.
        Called once the node is done, outside any callback: a wait inside one would stall every node of a
        one-process twin (the vehicle, waiting there for the bridge's end-of-run message, was declared lost
        once while the bridge waited for an external subscriber's acknowledgements)."""
        delivered = True
        for pub in getattr(self, 'final_publishers', ()):
            left = max(deadline - time.monotonic(), 0.0)
            delivered = pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))) and delivered
        return delivered

    def finish(self, fault: str | None = None) -> None:
        """Mark the node finished (optionally with a fault that makes its exit code 1)."""
        if fault and self.fault is None:
            self.fault = fault
        if not self.done.done():
            self.done.set_result(self.fault is None)

    def interrupt(self, signum: int) -> None:
        """Stop now because of signal ``signum``: record it (exit code 128 + signum) and finish."""
        self.stop_signal = int(signum)
        self.on_interrupt(f'interrupted by {signal_name(signum)}')

    def on_interrupt(self, reason: str) -> None:
        """What a node does when interrupted (default: finish with ``reason`` as the fault)."""
        self.phase = Phase.DONE
        self.finish(reason)

    @property
    def exit_code(self) -> int:
        if self.stop_signal is not None:
            return exit_code_for_signal(self.stop_signal)
        return EXIT_OK if self.fault is None else EXIT_FAILURE


class Interrupted(BaseException):
    """A stop signal arrived while :class:`StopSignals` was raising (start-up); ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = signum


class StopSignals:
    """SIGINT and SIGTERM handlers for a twin process (main thread only; elsewhere they stay as they are).

    A signal is recorded in :attr:`received` (the first one wins); while :attr:`raising` is true the
    handler also raises :class:`Interrupted`, so slow start-up work (imports, building the scenario)
    stops at once. The previous handlers come back on exit.
    """

    def __init__(self) -> None:
        self.received: int | None = None
        self.raising = False
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signum
        if self.raising:
            raise Interrupted(signum)

    def __enter__(self) -> StopSignals:
        global _ACTIVE_STOP
        try:
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
            _ACTIVE_STOP = self
        except ValueError:          # not the main thread: leave signal handling to the caller
            self._previous.clear()
        return self

    def __exit__(self, *exc) -> None:
        global _ACTIVE_STOP
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
        if _ACTIVE_STOP is self:
            _ACTIVE_STOP = None

    @contextmanager
    def raising_now(self) -> Iterator[None]:
        """Raise :class:`Interrupted` from the handler inside the block (and at once if one came already)."""
        if self.received is not None:
            raise Interrupted(self.received)
        self.raising = True
        try:
            yield
        finally:
            self.raising = False


_ACTIVE_STOP: StopSignals | None = None      # the process's stop-signal handlers while run_node_main runs


@contextmanager
def interruptible() -> Iterator[None]:
    """Inside the block a stop signal (SIGINT, SIGTERM) raises :class:`Interrupted` at once, also when it came
    before the block: for slow end-of-run work (the monitor's summary, history and plot), so a signal then
    stops the process within a second and the summary written afterwards says it was interrupted. Outside
    ``run_node_main``'s handlers or off the main thread it does nothing."""
    import threading

    stop = _ACTIVE_STOP
    if stop is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    with stop.raising_now():
        yield


def make_executor(kind: str | None = None, context=None):
    """The executor of a twin process: the rclpy ``EventsExecutor`` (5–7× faster per message here) unless
    ``kind`` (or ``VBI_TWIN_EXECUTOR``) is ``single``."""
    from rclpy.executors import SingleThreadedExecutor

    kind = kind or os.environ.get('VBI_TWIN_EXECUTOR', 'events')
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    from rclpy.experimental.events_executor import EventsExecutor

    try:
        sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        # rclpy's EventsExecutor enables faulthandler on sys.stderr, which must be a real file; under an
        # output capture (pytest, notebooks) hand it the process's own stderr.
        captured, sys.stderr = sys.stderr, sys.__stderr__
        try:
            return EventsExecutor(context=context)
        finally:
            sys.stderr = captured
    return EventsExecutor(context=context)


def run_node_main(make_node: Callable[[], Node], args: Sequence[str] | None = None) -> int:
    """The Jazzy main idiom for one twin node; returns the process exit code.

    ``rclpy.init(args)`` (rclpy's own signal handlers off: SIGINT and SIGTERM are handled here); bad
    parameters or scenario → one line on stderr and exit 2; spin (on :func:`make_executor`) until the
    node is done (co-simulation) or a stop signal arrives (checked every ``SPIN_SLICE_S``), which the node
    handles (:meth:`TwinNodeMixin.interrupt`) before exiting 130 (SIGINT) or 143 (SIGTERM);
    ``destroy_node`` and ``try_shutdown`` always.
    """
    node = None
    code = EXIT_OK
    with StopSignals() as stop:
        try:
            with stop.raising_now():
                rclpy.init(args=list(args) if args is not None else sys.argv,
                           signal_handler_options=SignalHandlerOptions.NO)
                node = make_node()
        except FieldError as exc:
            print(f'error: {exc}', file=sys.stderr)
            _shutdown(node)
            return EXIT_BAD_INPUT
        except Interrupted as stopped:         # stopped while starting: the exit code says it all
            _shutdown(node)
            return exit_code_for_signal(stopped.signum)
        try:
            executor = make_executor()
            executor.add_node(node)
            try:
                # a finite timeout in a loop: the EventsExecutor's untimed spin_until_future_complete does not
                # return once the future is done (rclpy 7.1); the loop also notices stop signals
                while rclpy.ok(context=node.context) and stop.received is None and \
                        not (getattr(node, 'exit_when_done', True) and node.done.done()):
                    executor.spin_until_future_complete(node.done, timeout_sec=SPIN_SLICE_S)
            except (KeyboardInterrupt, ExternalShutdownException):
                pass
            finally:
                executor.shutdown()
            if stop.received is not None and node.stop_signal is None:
                node.interrupt(stop.received)
            if stop.received is None:
                node.deliver_last_messages(time.monotonic() + ACK_TIMEOUT_S)
            code = node.exit_code
            if node.fault and node.stop_signal is None:
                print(f'error: {node.get_name()}: {node.fault}', file=sys.stderr)
        finally:
            _shutdown(node)
    return code


def exit_now(code: int) -> None:
    """End a node process with ``code`` at once, after its orderly shutdown (``run_node_main`` returned):
    flush the standard streams and the logging module, then skip the interpreter's module teardown
    (about 1 s with numba and rclpy loaded), so a stop signal ends the process well within a second."""
    import logging

    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    logging.shutdown()
    os._exit(code)


def _shutdown(node: Node | None) -> None:
    if node is not None:
        node.destroy_node()
    rclpy.try_shutdown()


def wall_timer(node: Node, period_s: float, callback: Callable[[], None]):
    """A timer on the steady (wall) clock: it fires even while simulation time is frozen (use_sim_time)."""
    return node.create_timer(period_s, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


class OutputStream:
    """A streamed output of a twin node (a volatile topic): raw sends (:func:`raw_sender`), the count of
    messages sent, and whether anyone takes them now (:meth:`wanted`).

    A message published on a volatile topic with no subscription matched reaches no one, so the nodes skip
    computing, serialising and sending an output nobody subscribes to: the check costs about what sending to
    no one does (2 µs), sending to a subscriber 5–20 times that, plus the encoding (``bench/bench_publish.py``,
    docs/ros.md). A subscriber that matches during a run gets the output from the next block on, as DDS gives
    a late subscriber of a volatile topic only what is written after it matched.
    """

    def __init__(self, publisher) -> None:
        self.publisher = publisher
        self.topic = publisher.topic_name
        self._send = raw_sender(publisher)
        self.sent = 0

    def wanted(self) -> bool:
        """Whether a subscription is matched now."""
        return self.publisher.get_subscription_count() > 0

    def send(self, data: bytes) -> None:
        self._send(data)
        self.sent += 1


def sent_counts(streams: Sequence[OutputStream]) -> dict[str, int]:
    """Diagnostics key-values ``sent[<topic>]``: messages each output stream sent (0: nobody subscribed)."""
    return {f'sent[{s.topic}]': s.sent for s in streams}


def raw_sender(publisher) -> Callable[[bytes], None]:
    """Send serialised bytes on ``publisher`` without rclpy's per-message wrapper (``Publisher.publish``:
    a type dispatch and a handle guard, which cost more than the send itself): for a twin node's hot
    outputs, sent from its executor's one thread and never after the node is destroyed."""
    return publisher.handle.publish_raw
