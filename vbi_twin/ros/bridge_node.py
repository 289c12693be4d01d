"""bridge_node: the modal bridge of a scenario, stepped with PIM, owning simulation time (/clock).

Block lock-step (see docs/ros.md): the vehicle announces the contact points of the coming steps on
``vehicle/wheel_positions``; for the next block of n steps (``block_steps``, default the largest within
``max_latency``) the bridge answers on ``bridge/contact_prediction`` with the block's free contact
response and its block lower-triangular contact flexibility (``BlockBridge.predict``); the vehicle solves
the n coupled steps and publishes their loads on ``vehicle/wheel_loads``; the bridge commits them
(``BlockBridge.commit``) and publishes its outputs for every step, stamped ``k·dt``. With
``exchange: iterate`` the blocks are one step and the bridge instead answers trial loads with the contact
state they produce, until the vehicle sends final loads. All numerics are in ``vbi_twin.model``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, JointState, PointCloud2
from std_msgs.msg import Header

from vbi_twin.model.block_exchange import BlockBridge, BlockPrediction, LiveBlockSizer, advance_free
from vbi_twin.model.coupling import BridgeStepper
from vbi_twin.model.kinematics import entry_time
from vbi_twin.scenario import BuiltScenario

from . import topics
from .conversions import (
    CROSSING_START_NAMES,
    BlockWire,
    CloudEncoder,
    CloudReader,
    JointStateCodec,
    JointStateTemplate,
    OtherSessionError,
    PatchedMessage,
    RejectedMessageError,
    StepClock,
    cloud_fields,
    ns_from_time,
    read_joint_state,
    virtual_imu,
)
from .node_support import (
    OutputStream,
    Phase,
    TwinNodeMixin,
    awaited_topics,
    exit_now,
    missing_peers,
    missing_subscribers,
    raw_sender,
    run_node_main,
    sent_counts,
    wall_timer,
)
from .params import BRIDGE, declare
from .state_batch import StateBatchLayout
from .twin_model import block_steps, due_rows, load_built

POSITION_COLUMNS = ('step', 'x', 'y', 'vx')
FIELD_COLUMNS = ('x', 'y', 'z', 'vz', 'az')
CLOCK_STOPPED_S = 1.0         # wall s without /clock progress after which a live run stops waiting for it
FREE_RUN_CHUNK = 200          # free-vibration steps per timer callback (keeps the executor responsive)
LATENCY_WINDOW = 4096         # live: blocks whose latency the median and 99th percentile are taken over


class BridgeNode(TwinNodeMixin, Node):
    """Modal bridge integrated by PIM; answers the vehicle's contact points with predictions."""

    def __init__(self, built: BuiltScenario | None = None, *, parameter_overrides: Sequence[Parameter] = (),
                 cli_args: Sequence[str] | None = None, context=None) -> None:
        super().__init__('bridge_node', parameter_overrides=list(parameter_overrides),
                         cli_args=list(cli_args) if cli_args else None, context=context)
        self._init_twin()
        self.values = declare(self, BRIDGE)
        v = self.values
        self.exit_when_done = bool(v['exit_when_done'])
        self.await_subscribers = awaited_topics(self, v['await_subscribers'])
        self._init_exchange(built or load_built(str(v['scenario']), float(v['speed']), list(v['overrides'])))
        b = self.built
        self.stepper = BridgeStepper(b.bridge, b.dt)
        self.iterate = v['exchange'] == 'iterate'
        self.block_steps = 1 if self.iterate else block_steps(v, b)
        self.blocks = BlockBridge(self.stepper, self.block_steps)
        self.blocks.warm_up()
        self.session = str(v['session'])
        self.wire = BlockWire(self.wheels, b.bridge.n_modes, self.session)
        self.positions_reader = CloudReader(self.session, POSITION_COLUMNS)
        self.tpl_trial = JointStateTemplate(self.wheels, self.session)
        nc = self.n_wheels
        self.raw_contact = JointStateCodec(self.wheels, topics.DECK_FRAME, (nc, nc, nc))
        self.mode_names = [f'mode_{int(i) + 1}' for i in b.selected]
        m = b.bridge.n_modes
        self.raw_modal = JointStateCodec(self.mode_names, '', (m, m, m))
        node_x = np.asarray(b.bridge.shapes.node_x, float)
        self.field_xy = np.column_stack([node_x, np.zeros_like(node_x)])
        self.field_phi = b.bridge.shapes.values(node_x, np.zeros_like(node_x))          # (n_nodes, m)
        self.sensor_names = list(b.sensors)
        sxy = np.array([b.sensors[s] for s in self.sensor_names], float).reshape(-1, 2)
        self.sensor_phi = b.bridge.shapes.values(sxy[:, 0], sxy[:, 1]) if len(sxy) else np.zeros((0, 0))
        self.raw_field = CloudEncoder(topics.DECK_FRAME, cloud_fields(FIELD_COLUMNS))
        self.batch_layout = StateBatchLayout(b.bridge.n_modes, self.wheels)
        # frame_id: the session, as on the lock-step (the monitor takes only its own twin's batches)
        self.raw_batch = CloudEncoder(self.session or topics.DECK_FRAME, cloud_fields(self.batch_layout.columns))
        self.batch = np.zeros((int(v['batch_steps']), self.batch_layout.width))
        self.batch_rows = 0
        self._two_zeta_omega, self._omega2 = 2 * b.bridge.zeta * b.bridge.omega, b.bridge.omega**2
        self.decimation = {k: int(v[f'{k}_decimation']) for k in ('clock', 'state', 'field', 'imu')}

        # live: ROS time, events
        self.live = bool(v['realtime'])
        self.publish_clock = bool(v['publish_clock']) and not self.live    # live: ROS time is another's
        self.out_clock = StepClock(b.dt)               # output stamps: epoch (ROS time of step 0) + k·dt
        self.triggered = self.live and bool(v['trigger'])
        # live with the default block: its length follows the measured overhead, within max_latency
        self.sizer = (LiveBlockSizer(b.dt, float(v['max_latency']), self.block_steps)
                      if self.live and not self.iterate and int(v['block_steps']) == 0 else None)
        self.crossing_last_step = self.last_step       # the vehicle's last step; outputs run on to last_step
        self.tail_steps = int(round(float(v['event_tail']) / b.dt)) if self.triggered else 0
        self.output_last = self.last_step + self.tail_steps   # last output step of a crossing (tail included)
        self.crossing_active = False
        self.event_index = 0
        self.deck_ns: int | None = None                # live, between events: ROS time of the deck state
        self.triggers: list[int] = []                  # pending entry instants (ROS ns)
        self.t_enter_s = entry_time(b.traffic.paths[0], b.traffic.vehicles[0].contact_x, b.deck_length)
        self.paced_block = False
        self.start_on_clock = False                    # live on /clock: start once ROS time has begun
        self.clock_seen = (-1, time.monotonic())       # last ROS time read (ns) and the wall time it changed
        # retransmission: a lost sample of the reliable exchange is repaired only at the DDS heartbeat (s);
        # the lock-step re-sends after topics.RESEND_S and drops exact duplicates
        self.sent_prediction: bytes | None = None
        self.last_resend_wall = 0.0
        self.resent = 0
        self.duplicates = 0
        self.last_commit: tuple[int, bytes] | None = None      # first step and loads of the last committed block
        self.last_horizon: tuple[int, bytes] | None = None     # first step and rows of the last positions

        # lock-step state
        self.step = -1                                 # last committed step (-1: not initialised)
        self.positions_first = 0                       # step of the first row of positions
        self.positions = np.zeros((0, self.n_wheels, 3))   # announced contact points (x, y, vx) from there on
        self.loads: dict[int, np.ndarray] = {}
        self.prediction: BlockPrediction | None = None
        self.blocks_done = 0
        self.latency_max_s = 0.0                       # live: wall delay of a block's first step behind its instant
        self.latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)    # the last blocks' delays, s
        self.last_request_wall = 0.0
        self.pace_origin_wall: float | None = None     # wall time of step 0 (live pacing origin)
        self.free_steps = 0
        self.crossing_wall_s: float | None = None      # wall s from the start to the last step (its own pacing)
        self.trial_replies = 0
        self.contact_w = np.zeros(self.n_wheels)
        self.contact_wd = np.zeros(self.n_wheels)
        self.contact_q = np.zeros(self.n_wheels)

        q = topics.EXCHANGE_QOS
        self.pub_prediction = self.create_publisher(JointState, topics.CONTACT_PREDICTION, q)
        self.pub_start = self.create_publisher(JointState, topics.CROSSING_START, topics.START_QOS)
        self.tpl_start = JointStateTemplate(list(CROSSING_START_NAMES), self.session)
        self.pub_trial = self.create_publisher(JointState, topics.TRIAL_CONTACT_STATE, q)
        self.pub_contact = self.create_publisher(JointState, topics.CONTACT_STATE, topics.STATE_QOS)
        self.pub_modal = self.create_publisher(JointState, topics.MODAL_STATE, topics.STATE_QOS)
        self.pub_field = self.create_publisher(PointCloud2, topics.DECK_FIELD, topics.STATE_QOS)
        self.pub_batch = self.create_publisher(PointCloud2, topics.STATE_BATCH, topics.STATE_QOS)
        self.pub_imu = [self.create_publisher(Imu, topics.virtual_imu_topic(s), topics.STATE_QOS)
                        for s in self.sensor_names]
        self.pub_clock = self.create_publisher(Clock, topics.CLOCK, topics.CLOCK_QOS)
        self.raw_clock = PatchedMessage(Clock(), stamp_path='clock')
        self.raw_imu = [virtual_imu(f'imu_{s}', b.gravity) for s in self.sensor_names]
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.send_prediction = raw_sender(self.pub_prediction)
        # streamed outputs: each computed and sent only while subscribed (state_batch always: the monitor's)
        self.stream_clock, self.stream_contact, self.stream_modal, self.stream_field, self.stream_batch = (
            OutputStream(pub) for pub in (self.pub_clock, self.pub_contact, self.pub_modal, self.pub_field,
                                          self.pub_batch))
        self.stream_imu = [OutputStream(pub) for pub in self.pub_imu]
        self.streams = [self.stream_clock, self.stream_contact, self.stream_modal, self.stream_field, self.stream_batch,
                        *self.stream_imu]
        self.final_publishers = [self.pub_start, *(s.publisher for s in self.streams)]
        self.create_subscription(PointCloud2, topics.WHEEL_POSITIONS, self._on_positions, q, raw=True)
        self.create_subscription(JointState, topics.WHEEL_LOADS, self._on_loads, q, raw=True)
        self.create_subscription(JointState, topics.TRIAL_LOADS, self._on_trial_loads, q)
        if self.triggered:
            self.create_subscription(Header, topics.TRIGGER, self._on_trigger, q)
        wall_timer(self, 0.05, self._watchdog)
        wall_timer(self, float(v['diagnostics_period']), self._publish_diagnostics)
        # live: a one-shot timer on ROS time, armed for the instant the next block is due (``_arm_pacing``);
        # on /clock (use_sim_time) it fires when /clock reaches it, and the watchdog pumps a stopped /clock
        self.pacing_timer = self.create_timer(1.0, self._on_pacing, autostart=False) if self.live else None
        self.free_timer = None
        self.free_until = self.last_step
        self.get_logger().info(
            f'bridge: {b.scenario.name}, {b.bridge.n_modes} modes, dt = {b.dt:.6g} s, {self.last_step} steps, '
            f'{self.n_wheels} wheels, exchange {v["exchange"]} ({self.block_steps} steps per round trip), '
            f'{"realtime" if v["realtime"] else "co-simulation"}, session {self.session}')

    # ------------------------------------------------------------------ inputs
    def _on_positions(self, data: bytes) -> None:
        """Contact points for a horizon of steps (received raw): rows (step, x, y, vx), wheels in order within a
        step."""
        try:
            stamp_ns, rows = self.positions_reader.read(data)
            if rows.shape[0] == 0 or rows.shape[0] % self.n_wheels:
                raise RejectedMessageError('wheel_count', f'{rows.shape[0]} points is not a whole number of steps '
                                                          f'of {self.n_wheels} wheels')
            block = rows.reshape(-1, self.n_wheels, len(POSITION_COLUMNS))
            steps = block[:, 0, 0].astype(np.int64)
            if np.any(block[:, :, 0] != steps[:, None]) or np.any(np.diff(steps) != 1):
                raise RejectedMessageError('bad_stamp', 'steps of a horizon must be consecutive, one per wheel row')
            first = self.clock.step_of_ns(stamp_ns)
            if int(steps[0]) != first:
                raise RejectedMessageError('bad_stamp', f'first row is step {steps[0]}, stamp says {first}')
            expected = self.positions_first + self.positions.shape[0]
            if first < expected and self.last_horizon == (first, rows.tobytes()):
                self.duplicates += 1                    # a retransmission of what was taken
                return
            if first < expected:
                raise RejectedMessageError('stale_stamp', f'horizon starts at step {first}, already have up to '
                                                          f'{expected - 1}')
            if first > expected:
                raise RejectedMessageError('future_stamp', f'horizon starts at step {first}, expected {expected}')
        except OtherSessionError as exc:
            self.ignore(topics.WHEEL_POSITIONS, exc)
            return
        except RejectedMessageError as exc:
            self.reject(topics.WHEEL_POSITIONS, exc)
            return
        self.positions = np.concatenate([self.positions, block[:, :, 1:]])
        self.last_horizon = (first, rows.tobytes())
        self._pump()

    def _take_positions(self, first: int, n: int) -> np.ndarray | None:
        """Contact points (n, nc, 3) of steps first … first + n − 1 once announced (older rows dropped)."""
        offset = first - self.positions_first
        if offset + n > self.positions.shape[0]:
            return None
        rows = self.positions[offset:offset + n]
        self.positions = self.positions[offset + n:]
        self.positions_first = first + n
        return rows

    def _on_loads(self, data: bytes) -> None:
        """Wheel loads of a block, received raw: fixed-layout fast path, full deserialisation otherwise."""
        pending = self.prediction
        try:
            ns, _, _, q = self.wire.decode_loads(data, pending.n_steps if pending is not None else 1)
            if self.last_commit == (self.clock.step_of_ns(ns), q.tobytes()):
                self.duplicates += 1                    # a retransmission of the block just committed
                return
            step = self.clock.expect_step(ns, self.step + 1)
            if step > 0 and pending is None:
                raise RejectedMessageError('future_stamp', f'loads for step {step} before its prediction')
            n_expected = pending.n_steps if step > 0 else 1
            if q.shape[0] != n_expected:
                raise RejectedMessageError('wheel_count', f'{q.shape[0]} steps of loads for a block of {n_expected}')
        except OtherSessionError as exc:
            self.ignore(topics.WHEEL_LOADS, exc)
            return
        except RejectedMessageError as exc:
            self.reject(topics.WHEEL_LOADS, exc)
            return
        if self.phase in (Phase.FREE, Phase.DONE):
            self.reject(topics.WHEEL_LOADS, RejectedMessageError('stale_stamp', 'vehicle declared lost'))
            return
        self.loads[step] = q
        self._pump()

    def _on_trial_loads(self, msg: JointState) -> None:
        try:
            self.wire.check_session(msg.header.frame_id)
        except OtherSessionError as exc:
            self.ignore(topics.TRIAL_LOADS, exc)
            return
        try:
            (q,) = read_joint_state(msg, self.wheels, ('effort',))
            step = self.clock.expect_step(msg.header.stamp, self.step + 1)
            if self.prediction is None or self.prediction.first_step != step:
                raise RejectedMessageError('future_stamp', f'trial loads for step {step} before its positions')
        except RejectedMessageError as exc:
            self.reject(topics.TRIAL_LOADS, exc)
            return
        pred = self.prediction
        w = pred.w_free[0] - pred.A_w[0] @ q
        wd = pred.wd_free[0] - pred.A_v[0] @ q
        self.last_request_wall = time.monotonic()
        self.trial_replies += 1
        self.pub_trial.publish(self.tpl_trial.fill(ns_from_time(msg.header.stamp), w, wd, q))

    # ------------------------------------------------------------------ lock-step
    def _ros_now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _due_ns(self, step: int) -> int:
        """Live: the ROS time (ns) at which step ``step`` is due, its instant epoch + k·dt scaled by
        ``realtime_factor``."""
        return self.out_clock.epoch_ns + math.ceil(self.clock.ns(step) / float(self.values['realtime_factor']))

    def _due(self, step: int) -> bool:
        """Live pacing on ROS time: may step ``step`` be computed now?"""
        if not self.live:
            return True
        now = self._ros_now_ns()
        if now != self.clock_seen[0]:
            self.clock_seen = (now, time.monotonic())
        elif time.monotonic() - self.clock_seen[1] > CLOCK_STOPPED_S and self.get_parameter('use_sim_time').value:
            self.paced_block = False                # /clock stopped (the replayed bag is over): run on, unpaced
            return True
        return now >= self._due_ns(step)

    def _arm_pacing(self, step: int) -> None:
        """Live: fire the pacing timer once, when step ``step`` is due (no polling: a block is released at
        its instant, up to the executor's wake-up)."""
        timer = self.pacing_timer
        timer.timer_period_ns = max(self._due_ns(step) - self._ros_now_ns(), 1)
        timer.reset()

    def _on_pacing(self) -> None:
        self.pacing_timer.cancel()                  # one shot: _pump arms it again for the next block
        self._pump()

    # ------------------------------------------------------------------ crossings and events
    def _on_peers(self) -> None:
        """All peers present: start the crossing now (co-simulation at t = 0, live at the ROS time now), or,
        with a trigger, wait for the first event."""
        if self.live and self._ros_now_ns() == 0:
            self.get_logger().info('live: waiting for ROS time (use_sim_time: the first /clock message)')
            self.start_on_clock = True
        elif not self.triggered:
            self._begin_crossing(self._ros_now_ns() if self.live else 0, more=False)
        else:
            self.get_logger().info(f'live: waiting for vehicle events ({self.values["trigger"]})')

    def _begin_crossing(self, epoch_ns: int, more: bool) -> None:
        """Reset the lock-step for a crossing whose step 0 is at ``epoch_ns`` (output time base) and tell the
        vehicle to start; the deck keeps its state."""
        self.out_clock = StepClock(self.built.dt, int(epoch_ns))
        self.step = -1
        self.positions_first, self.positions = 0, self.positions[:0]
        self.loads.clear()
        self.prediction = None
        self.crossing_active = True
        self.pub_start.publish(self.tpl_start.fill(int(epoch_ns), np.array([self.event_index, float(more)])))
        self._pump()

    def _on_trigger(self, msg: Header) -> None:
        """A vehicle entered the deck (front contact at x = 0) at the message's stamp (ROS time)."""
        try:
            self.wire.check_session(msg.frame_id)
        except OtherSessionError as exc:
            self.ignore(topics.TRIGGER, exc)
            return
        self.triggers.append(ns_from_time(msg.stamp) - round(self.t_enter_s * 1e9))
        self._next_event()

    def _next_event(self) -> None:
        """Between events: start the next queued one, after the deck's free vibration up to its instant."""
        if self.crossing_active or not self.triggers or self.phase != Phase.RUNNING:
            return
        epoch = self.triggers.pop(0)
        if self.deck_ns is not None:
            gap = round((epoch - self.deck_ns) / (self.built.dt * 1e9))
            if gap < 0:
                self.get_logger().warning(f'event at {epoch * 1e-9:.3f} s entered before the previous one was '
                                          f'done; it starts {-gap * self.built.dt:.3f} s late')
                gap = 0
            advance_free(self.stepper, gap)
            epoch = self.deck_ns + round(gap * self.built.dt * 1e9)
        self.get_logger().info(f'event {self.event_index}: crossing from {epoch * 1e-9:.6f} s (ROS time)')
        self._begin_crossing(epoch, more=True)

    def _end_crossing(self) -> None:
        """After the last step (and, live with a trigger, the tail): finish, or wait for the next event."""
        self.crossing_active = False
        if not self.triggered or self.fault:
            self._complete()
            return
        self.deck_ns = self.out_clock.ns(self.step)
        self.event_index += 1
        self._flush_batch()
        limit = int(self.values['max_events'])
        if limit and self.event_index >= limit:
            self._complete()
            return
        self._next_event()

    def _pump(self) -> None:
        """Advance the lock-step as far as the received messages allow. The outputs of a committed block
        are published after the next block's prediction, off the round trip's critical path."""
        if not self.crossing_active:
            return
        committed: list[tuple] = []
        try:
            self._advance(committed)
        finally:
            for args in committed:
                self._publish_outputs(*args)
        if self.phase == Phase.RUNNING and self.crossing_active and self.step >= self.crossing_last_step \
                and self.free_timer is None:
            if self.tail_steps:
                self.free_until = self.step + self.tail_steps
                self.free_timer = wall_timer(self, 0.001, self._free_run)
            else:
                self._end_crossing()

    def _advance(self, committed: list[tuple]) -> None:
        """The lock-step proper: initialise, commit received blocks, release the next prediction."""
        while self.phase == Phase.RUNNING and self.step < self.crossing_last_step:
            if self.step < 0:
                if 0 not in self.loads:
                    return
                pts = self._take_positions(0, 1)
                if pts is None:
                    return
                q0 = self.loads.pop(0)
                self.last_commit = (0, q0.tobytes())
                self.stepper.initialize(pts[0, :, 0], pts[0, :, 1], q0[0])
                self.step = 0
                self.pace_origin_wall = time.monotonic()
                st = self.stepper
                committed.append((0, st.xi[None], st.xi_dot[None], st.p[None], pts[:, :, 0], np.zeros_like(q0),
                                  np.zeros_like(q0), q0))
                continue
            pred = self.prediction
            if pred is not None:
                if pred.first_step not in self.loads:
                    return
                q = self.loads.pop(pred.first_step)
                self.last_commit = (pred.first_step, q.tobytes())
                done = self.blocks.commit(pred, q)
                self.step = pred.last_step
                self.prediction = None
                self.blocks_done += 1
                self.contact_q = q[-1]
                committed.append((pred.first_step, done.xi, done.xi_dot, done.p, self.pending_x, done.w, done.wd, q))
                self._track_latency(pred.first_step, pred.last_step - pred.first_step + 1)
                continue
            first = self.step + 1
            n = min(self._block_length(first), self.crossing_last_step - self.step)
            if self.positions_first + self.positions.shape[0] < first + n:
                return
            if not self._due(first + n - 1):
                self.paced_block = True
                self._arm_pacing(first + n - 1)
                return
            pts = self._take_positions(first, n)
            self.prediction = self.blocks.predict(pts[:, :, 0], pts[:, :, 1], pts[:, :, 2])
            self.pending_x = pts[:, :, 0]
            self.last_request_wall = time.monotonic()
            if not self.iterate:
                self.sent_prediction = self.wire.encode_prediction(self.clock.ns(first), self.prediction)
                self.send_prediction(self.sent_prediction)
            else:
                # iterate exchange: open the step with the deck state under the previous step's loads
                q = self.contact_q
                p = self.prediction
                self.pub_trial.publish(self.tpl_trial.fill(self.clock.ns(first), p.w_free[0] - p.A_w[0] @ q,
                                                           p.wd_free[0] - p.A_v[0] @ q, q))
            return

    def _block_length(self, first: int) -> int:
        """Steps of the block from step ``first``: live with the default block, the sizer's while the bridge keeps
        up with its instants, and the default block once even that is already due. Behind its instants, a
        shorter block cannot bring the latency within ``max_latency`` and only adds round trips; and no paced
        block is measured then, so a stall's overhead stayed budgeted: under load the in-process twin went on
        in 1-step blocks at RTF 0.47."""
        if self.sizer is None or self._ros_now_ns() >= self._due_ns(first + self.block_steps - 1):
            return self.block_steps
        return self.sizer.steps()

    def _track_latency(self, first: int, n_steps: int) -> None:
        """Live: how late (s) a paced block (first step ``first``, ``n_steps`` steps) is committed behind its
        first step's instant (ROS time), which also sizes the next blocks (:class:`LiveBlockSizer`); blocks
        computed while catching up after a late trigger are not paced and not counted."""
        if self.live and self.paced_block:
            late = (self._ros_now_ns() - self._due_ns(first)) * 1e-9
            self.latency_max_s = max(self.latency_max_s, late)
            self.latencies.append(late)
            if self.sizer is not None:
                self.sizer.record(n_steps, late)
        self.paced_block = False

    def latency_stats(self) -> dict[str, float]:
        """Live: the delay (s) of a paced block's first step behind its instant, largest since the start and
        median and 99th percentile over the last ``LATENCY_WINDOW`` blocks (NaN before the first); with the
        default block, the shortest block used and the overhead budgeted now (s)."""
        lat = np.asarray(self.latencies, float)
        median, p99 = np.percentile(lat, (50, 99)) if lat.size else (math.nan, math.nan)
        stats = {'latency_max_s': self.latency_max_s, 'latency_median_s': float(median), 'latency_p99_s': float(p99)}
        if self.sizer is not None:
            stats.update(block_steps_shortest=float(self.sizer.shortest), overhead_budget_s=self.sizer.overhead_s)
        return stats

    def _publish_outputs(self, first: int, xi: np.ndarray, xid: np.ndarray, p: np.ndarray, contact_x: np.ndarray,
                         contact_w: np.ndarray, contact_wd: np.ndarray, contact_q: np.ndarray,
                         vehicle_loads: bool = True) -> None:
        """Everything the bridge publishes for committed steps first … first + n − 1 (arrays (n, ·)),
        each stamped step·dt. The values of the decimated outputs are computed for all their steps at once
        and written into messages serialised once (``PatchedMessage``, ``JointStateCodec``, ``CloudEncoder``)."""
        n = xi.shape[0]
        xidd = p - self._two_zeta_omega * xid - self._omega2 * xi
        self.contact_x, self.contact_w, self.contact_wd, self.contact_q = (
            contact_x[-1], contact_w[-1], contact_wd[-1], contact_q[-1])
        done = 0
        commit_wall_s = self.running_s()
        while done < n:
            take = min(n - done, self.batch.shape[0] - self.batch_rows)
            r, k = slice(self.batch_rows, self.batch_rows + take), slice(done, done + take)
            self.batch_layout.fill(self.batch[r], np.arange(first + done, first + done + take), vehicle_loads,
                                   commit_wall_s, xi[k], xid[k], xidd[k], contact_x[k], contact_q[k])
            self.batch_rows += take
            done += take
            if self.batch_rows == self.batch.shape[0] or first + done - 1 >= self.output_last:
                self._flush_batch()
        dec, last, ns_of = self.decimation, self.output_last, self.out_clock.ns
        due: dict[int, tuple[list[int], list[int]]] = {}    # decimation → (rows, their output stamps)

        def due_at(decimation: int) -> tuple[list[int], list[int]]:
            if decimation not in due:
                rows = due_rows(first, n, decimation, last)
                due[decimation] = rows, [ns_of(first + j) for j in rows]
            return due[decimation]

        if self.publish_clock and self.stream_clock.wanted():
            for j in due_at(dec['clock'])[0]:
                self.stream_clock.send(self.raw_clock.encode(self.clock.ns(first + j)))
        contact, modal = self.stream_contact.wanted(), self.stream_modal.wanted()
        if contact or modal:
            for j, ns in zip(*due_at(dec['state']), strict=True):
                if contact:
                    self.stream_contact.send(self.raw_contact.encode(ns, contact_w[j], contact_wd[j], contact_q[j]))
                if modal:
                    self.stream_modal.send(self.raw_modal.encode(ns, xi[j], xid[j], xidd[j]))
        rows, stamps = due_at(dec['field']) if self.stream_field.wanted() else ([], [])
        if rows:
            field = np.empty((len(rows),) + self.field_xy.shape[:1] + (len(FIELD_COLUMNS),))
            field[:, :, :2] = self.field_xy                     # (k, n_nodes, 5): x, y, then w, w', w''
            field[:, :, 2] = xi[rows] @ self.field_phi.T
            field[:, :, 3] = xid[rows] @ self.field_phi.T
            field[:, :, 4] = xidd[rows] @ self.field_phi.T
            for i, ns in enumerate(stamps):
                self.stream_field.send(self.raw_field.encode(ns, field[i]))
        imu = [i for i, out in enumerate(self.stream_imu) if out.wanted()]
        rows, stamps = due_at(dec['imu']) if imu else ([], [])
        if rows:
            acc = (xidd[rows] @ self.sensor_phi[imu].T + self.built.gravity).tolist()
            for ns, values in zip(stamps, acc, strict=True):
                for i, a in zip(imu, values, strict=True):
                    self.stream_imu[i].send(self.raw_imu[i].encode(ns, a))

    def _flush_batch(self) -> None:
        """Publish the buffered rows (one per step) on bridge/state_batch, stamped with the first step."""
        if self.batch_rows == 0:
            return
        rows = self.batch[:self.batch_rows]
        self.stream_batch.send(self.raw_batch.encode(self.out_clock.ns(int(rows[0, 0])), rows))
        self.batch_rows = 0

    def _complete(self) -> None:
        """The run is over: say so on crossing_start (event −1; the vehicle ends its crossing on it: every load
        it sent is committed) and report; the outputs are delivered before the node goes
        (``final_publishers``, :meth:`TwinNodeMixin.deliver_last_messages`)."""
        self.phase = Phase.DONE
        self.pub_start.publish(self.tpl_start.fill(self.out_clock.ns(max(self.step, 0)), np.array([-1.0, 0.0])))
        self._publish_diagnostics()
        self.crossing_wall_s = wall = self.running_s()
        sim = self.clock.seconds(self.step)
        self.get_logger().info(f'crossing done: {self.step} steps in {wall:.3f} s wall '
                               f'({self.step / max(wall, 1e-9):.0f} steps/s, RTF {sim / max(wall, 1e-9):.2f})')
        self.finish(self.fault)

    # ------------------------------------------------------------------ faults and timers
    def _watchdog(self) -> None:
        now = time.monotonic()
        v = self.values
        if self.phase == Phase.WAITING_PEERS:
            missing = missing_peers(
                self, publishers=[(topics.WHEEL_POSITIONS, 'vehicle_node'), (topics.WHEEL_LOADS, 'vehicle_node')],
                subscribers=[(self.pub_prediction, 'vehicle_node'), (self.pub_start, 'vehicle_node')]
                + ([(self.pub_batch, 'monitor_node')] if v['wait_for_monitor'] else []))
            missing += missing_subscribers(self, self.await_subscribers, others=True)
            hint = 'start vehicle_node/monitor_node' + (' and the subscribers of await_subscribers'
                                                        if self.await_subscribers else '')
            self.await_peers(missing, 'the co-simulation peers', hint, self._on_peers)
            return
        if self.start_on_clock and self._ros_now_ns() > 0:
            self.start_on_clock = False
            self._on_peers()
        if self.live and self.phase == Phase.RUNNING and self.paced_block and self.prediction is None:
            self._pump()                        # a block held for its instant: the fallback if /clock stopped
        if self.phase == Phase.RUNNING and self.prediction is not None and self.sent_prediction is not None \
                and not self.iterate and now - max(self.last_request_wall, self.last_resend_wall) > topics.RESEND_S:
            self.pub_prediction.publish(self.sent_prediction)
            self.last_resend_wall = now
            self.resent += 1
        if self.phase == Phase.RUNNING and self.prediction is not None and \
                now - self.last_request_wall > float(v['step_timeout']):
            msg = (f'vehicle_node lost: no wheel loads for step {self.prediction.first_step} within '
                   f'{v["step_timeout"]:g} s; continuing in free vibration')
            self.get_logger().error(msg)
            self.fault = msg
            self.phase = Phase.FREE
            self.prediction = None
            self.positions = self.positions[:0]
            self.free_until = self.output_last = self.last_step
            self.free_timer = wall_timer(self, 0.001, self._free_run)

    def _free_run(self) -> None:
        """Free vibration up to ``free_until``, paced like the crossing: after the vehicle is lost, or the
        tail after a live event's crossing. No contact load; batches flag ``vehicle_loads = 0``."""
        st = self.stepper
        states = []
        first = self.step + 1
        while len(states) < FREE_RUN_CHUNK and self.step < self.free_until and self._due(self.step + 1):
            st.free_step()
            self.free_steps += 1
            self.step += 1
            states.append((st.xi, st.xi_dot, st.p))
        if states:
            xi, xid, p = (np.array(a) for a in zip(*states, strict=True))
            zero = np.zeros((len(states), self.n_wheels))
            self._publish_outputs(first, xi, xid, p, zero, zero, zero, zero, vehicle_loads=False)
        if self.step >= self.free_until:
            if self.free_timer is not None:
                self.free_timer.cancel()
                self.destroy_timer(self.free_timer)
                self.free_timer = None
            self._end_crossing()

    def _publish_diagnostics(self) -> None:
        step = max(self.step, 0)
        values = {'sim_time_s': f'{self.clock.seconds(step):.9f}', 'last_step': self.last_step,
                  'free_vibration_steps': self.free_steps, 'trial_replies': self.trial_replies,
                  'session': self.session, 'block_steps': self.block_steps, 'blocks': self.blocks_done,
                  'resent': self.resent, 'duplicates_ignored': self.duplicates, **sent_counts(self.streams)}
        if self.live:
            values.update({k: f'{v:.6f}' for k, v in self.latency_stats().items()})
        self.publish_node_status(step, values)


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``bridge_node``."""
    return run_node_main(BridgeNode, args)


if __name__ == '__main__':
    exit_now(main())
