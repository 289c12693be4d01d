"""vehicle_node: every vehicle of a scenario (one node holds them all) and the road they ride.

It drives the block lock-step: it announces the contact points of the coming steps, receives the
bridge's prediction for a block of n steps (free response and block lower-triangular flexibility),
solves the n coupled steps by forward substitution (``BlockVehicle.solve``: per step the same contact
kernel as ``simulate``) and publishes their wheel loads. One node holds all vehicles because the deck
couples every wheel within a step: the coupled solve needs all of them at once. With
``exchange: iterate`` it instead iterates trial loads over DDS against the bridge's contact state
(Aitken-relaxed fixed point), one step per round trip: the partitioned baseline.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState, PointCloud2

from vbi_twin.model.block_exchange import BlockPrediction, BlockSolution, BlockVehicle
from vbi_twin.model.coupling import VehicleStepper
from vbi_twin.model.steppers import ContactPrediction
from vbi_twin.scenario import BuiltScenario

from . import topics
from .conversions import (
    BlockWire,
    CloudEncoder,
    JointStateTemplate,
    OtherSessionError,
    PatchedMessage,
    RejectedMessageError,
    StepClock,
    cloud_fields,
    ns_from_time,
    point_msg,
    read_crossing_start,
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
from .params import VEHICLE, declare
from .twin_model import (
    block_steps,
    contact_points_block,
    due_rows,
    load_built,
    vehicle_dof_offsets,
)

POSITION_COLUMNS = ('step', 'x', 'y', 'vx')


class _VehicleOutputs:
    """One vehicle's output topics (``vehicle/position``, ``vehicle/imu``), their messages serialised once,
    its DOF indices in the combined vehicle and its reference position at every step of the crossing."""

    def __init__(self, node: Node, i: int, vehicle, path, offset: int, t: np.ndarray) -> None:
        g = node.built.gravity
        dofs = vehicle.body_dofs
        nd = node.vehicle.n_dof

        def index(name: str, base: int = 0) -> int | None:
            return base + offset + dofs[name] if name in dofs else None

        self.bounce = index('bounce')
        self.roll, self.pitch = index('roll', nd), index('pitch', nd)     # rates: in the velocity half of y
        self.rates = 'pitch' in dofs or 'roll' in dofs
        self.x_ref = np.asarray(path.position(t), float)
        self.raw_position = PatchedMessage(point_msg(Time(), topics.DECK_FRAME, 0.0, path.y), ['point.x', 'point.z'])
        self.raw_imu = virtual_imu(f'{vehicle.name}_imu', g, rates=self.rates)
        self.position = OutputStream(node.create_publisher(
            PointStamped, topics.vehicle_topic(topics.VEHICLE_POSITION, i, vehicle.name), topics.STATE_QOS))
        self.imu = OutputStream(node.create_publisher(
            Imu, topics.vehicle_topic(topics.VEHICLE_IMU, i, vehicle.name), topics.STATE_QOS))


class VehicleNode(TwinNodeMixin, Node):
    """All vehicles of the scenario; solves each coupled step from the bridge's prediction."""

    def __init__(self, built: BuiltScenario | None = None, *, parameter_overrides: Sequence[Parameter] = (),
                 cli_args: Sequence[str] | None = None, context=None) -> None:
        super().__init__('vehicle_node', parameter_overrides=list(parameter_overrides),
                         cli_args=list(cli_args) if cli_args else None, context=context)
        self._init_twin()
        self.values = declare(self, VEHICLE)
        v = self.values
        self.exit_when_done = bool(v['exit_when_done'])
        self.await_subscribers = awaited_topics(self, v['await_subscribers'])
        self._init_exchange(built or load_built(str(v['scenario']), float(v['speed']), list(v['overrides'])))
        b = self.built
        sim = b.scenario.simulation
        self.traffic = b.traffic
        self.vehicle = b.traffic.combined
        self.stepper = VehicleStepper(self.vehicle, b.dt, method=sim.method, tol=sim.tol, max_iter=sim.max_iter,
                                      relax=sim.relax)
        self.iterate = v['exchange'] == 'iterate'
        self.block_steps = 1 if self.iterate else block_steps(v, b)
        self.blocks = BlockVehicle(self.stepper, b.dt, method=sim.method, tol=sim.tol, max_iter=sim.max_iter,
                                   relax=sim.relax)
        self.blocks.warm_up(b.bridge.n_modes)
        self.session = str(v['session'])
        self.wire = BlockWire(self.wheels, b.bridge.n_modes, self.session)
        self.tpl_trial = JointStateTemplate(self.wheels, self.session)
        self.output_decimation = int(v['output_decimation'])
        self.dof_offsets = vehicle_dof_offsets(b.traffic)
        self.raw_positions = CloudEncoder(self.session, cloud_fields(POSITION_COLUMNS))

        self.step = -1
        # the crossing's contact track, the same for every crossing: x, y, speed, road r, r' per step (one
        # vectorised evaluation before the run, so no crossing waits for it)
        pts = contact_points_block(self.traffic, np.arange(self.last_step + 1) * self.clock.dt)
        self.track = np.array([[getattr(p, a) for p in pts] for a in ('x', 'y', 'speed', 'r', 'rd')])
        self.sent_until = -1                       # last step whose contact points were announced
        self.last_send_wall = 0.0
        self.out_clock = StepClock(b.dt)           # output stamps: the crossing's epoch (ROS time live) + k·dt
        self.in_crossing = False
        self.crossings_done = 0                    # crossings started so far
        self.bridge_checked_wall = 0.0             # between crossings: last graph check for the bridge ...
        self.bridge_gone_wall: float | None = None  # ... and since when it has been missing
        self.more_crossings = False                # live with a trigger: go back to waiting after this one
        self.last_loads: tuple[int, bytes] | None = None   # first step and bytes of the last loads sent
        self.last_horizon = None                   # the last wheel_positions message sent
        self.last_resend_wall = 0.0
        self.resent = 0
        self.iterations_total = 0
        self.iterations_max = 0
        self.not_converged = 0
        self._trial_count = 0
        self._aitken: tuple[np.ndarray, float] | None = None

        q = topics.EXCHANGE_QOS
        self.pub_positions = self.create_publisher(PointCloud2, topics.WHEEL_POSITIONS, q)
        self.pub_loads = self.create_publisher(JointState, topics.WHEEL_LOADS, q)
        self.send_positions, self.send_loads = raw_sender(self.pub_positions), raw_sender(self.pub_loads)
        self.final_publishers = [self.pub_loads]
        self.pub_trial = self.create_publisher(JointState, topics.TRIAL_LOADS, q)
        steps_t = np.arange(self.last_step + 1) * self.clock.dt
        self.outputs = [_VehicleOutputs(self, i, vehicle, path, self.dof_offsets[i], steps_t)
                        for i, (vehicle, path) in enumerate(zip(b.traffic.vehicles, b.traffic.paths, strict=True))]
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.create_subscription(JointState, topics.CONTACT_PREDICTION, self._on_prediction, q, raw=True)
        self.create_subscription(JointState, topics.TRIAL_CONTACT_STATE, self._on_trial_state, q)
        self.start_subscription = None         # bridge/crossing_start, once the awaited outputs are subscribed
        self._subscribe_to_starts()
        wall_timer(self, 0.05, self._watchdog)
        wall_timer(self, float(v['diagnostics_period']), self._publish_diagnostics)
        self.get_logger().info(f'vehicles: {[veh.name for veh in b.traffic.vehicles]}, {self.n_wheels} wheels, '
                               f'exchange {v["exchange"]} ({self.block_steps} steps per round trip), '
                               f'session {self.session}')

    # ------------------------------------------------------------------ lock-step
    def _track(self, first: int, n: int) -> np.ndarray:
        """Contact track (5, n, nc): x, y, speed, road r, r' of steps first … first + n − 1."""
        return self.track[:, first:first + n]

    def _announce_positions(self, current: int) -> None:
        """Publish the contact points of the coming steps while fewer than half a horizon (at least two
        blocks) remain announced beyond ``current``."""
        horizon = max(int(self.values['position_horizon']), 2 * self.block_steps)
        while self.sent_until < self.last_step and self.sent_until - current <= horizon // 2:
            first, last = self.sent_until + 1, min(self.sent_until + horizon, self.last_step)
            x, y, speed = self._track(current, last - current + 1)[:3, first - current:]
            rows = np.column_stack([np.repeat(np.arange(first, last + 1, dtype=float), self.n_wheels), x.ravel(),
                                    y.ravel(), speed.ravel()])
            self.last_horizon = self.raw_positions.encode(self.clock.ns(first), rows)
            self.send_positions(self.last_horizon)
            self.sent_until = last

    def _subscribe_to_starts(self) -> None:
        """Take crossing starts (the bridge holds step 0 until this subscription is there) once every
        ``await_subscribers`` topic this node publishes has a matched subscriber, or, with a warning, after
        ``peer_timeout``/2."""
        missing = missing_subscribers(self, self.await_subscribers, others=False)
        waited_s = time.monotonic() - self.start_wall
        if missing and waited_s < 0.5 * float(self.values['peer_timeout']):
            return
        if missing:
            self.get_logger().warning(f'{", ".join(missing)} after {waited_s:.1f} s; starting without')
        self.start_subscription = self.create_subscription(JointState, topics.CROSSING_START,
                                                           self._on_crossing_start, topics.START_QOS)

    def _on_crossing_start(self, msg: JointState) -> None:
        """The bridge starts a crossing (event index, more to follow) at the stamp (the outputs' time base),
        or ends the run (event index < 0), which it does only once every load it was sent is committed."""
        if self.phase == Phase.DONE:
            return
        try:
            self.wire.check_session(msg.header.frame_id)
            event, more = read_crossing_start(msg)
        except OtherSessionError as exc:
            self.ignore(topics.CROSSING_START, exc)
            return
        except RejectedMessageError as exc:
            self.reject(topics.CROSSING_START, exc)
            return
        if event < 0:
            if self.step < 0 and not self.in_crossing and not self.crossings_done:
                self.fault = self.fault or 'bridge_node ended the run before any crossing (it gave up at start-up)'
                self.get_logger().error(self.fault)
            if self.in_crossing and self.phase == Phase.RUNNING:
                self.fault = self.fault or f'bridge_node ended the run with this crossing at step {self.step} ' \
                                           f'of {self.last_step}'
                self.get_logger().error(self.fault)
            self._complete(final=True)
            return
        if self.phase == Phase.FINISHING:         # the next crossing: the bridge has committed this one
            self._complete()
        if self.phase not in (Phase.WAITING_PEERS, Phase.RUNNING) or self.in_crossing:
            self.reject(topics.CROSSING_START, RejectedMessageError('stale_stamp', 'a crossing is under way'))
            return
        if self.phase == Phase.WAITING_PEERS:     # the bridge sees this node before its own peer check ran
            self.phase, self.run_start_wall = Phase.RUNNING, time.monotonic()
        self.out_clock = StepClock(self.clock.dt, ns_from_time(msg.header.stamp))
        self.more_crossings = bool(more)
        self.step, self.sent_until = -1, -1
        self.in_crossing = True
        self.crossings_done += 1
        self._start()

    def _start(self) -> None:
        """Step 0: quasi-static equilibrium on the road; announce contact points and send the loads."""
        r, rd = self._track(0, 1)[3:, 0]
        q0 = self.stepper.initialize(r, rd)
        self.step = 0
        st = self.stepper
        self._publish_block(0, BlockSolution(q0[None], st.y[None], st.F[None], np.zeros(1, dtype=np.int64)))

    def _publish_block(self, first: int, sol: BlockSolution) -> None:
        """Wheel loads of the solved steps first … first + n − 1, then the vehicle position and IMU topics
        (their values computed for all their steps at once, written into messages serialised once)."""
        n = sol.Q.shape[0]
        track = self._track(first, n)
        self.last_loads = (first, self.wire.encode_loads(self.clock.ns(first), track[0], track[2], sol.Q))
        self.send_loads(self.last_loads[1])
        self.last_send_wall = time.monotonic()
        # after the loads, off the round trip: more than a block of positions is still announced beyond this one
        self._announce_positions(first + n - 1)
        wanted = [(out, out.position.wanted(), out.bounce is not None and out.imu.wanted()) for out in self.outputs]
        wanted = [w for w in wanted if w[1] or w[2]]
        rows = due_rows(first, n, self.output_decimation, self.last_step) if wanted else []
        if not rows:
            return
        steps = [first + j for j in rows]
        stamps = [self.out_clock.ns(k) for k in steps]
        y = sol.y[rows]
        acc = self.blocks.accelerations(BlockSolution(sol.Q[rows], y, sol.F[rows], sol.iterations[rows])) \
            if any(w[2] for w in wanted) else None
        for out, position, imu_wanted in wanted:
            if position:
                x_ref = out.x_ref[steps].tolist()
                z = y[:, out.bounce].tolist() if out.bounce is not None else [0.0] * len(rows)
                for ns, x, zk in zip(stamps, x_ref, z, strict=True):
                    out.position.send(out.raw_position.encode(ns, x, zk))
            if not imu_wanted:
                continue
            imu = [acc[:, out.bounce] + self.built.gravity]
            if out.rates:
                # REP 103 body axes: roll about +x, nose-up pitch is a negative rotation about +y
                imu.append(y[:, out.roll] if out.roll is not None else np.zeros(len(rows)))
                imu.append(-y[:, out.pitch] if out.pitch is not None else np.zeros(len(rows)))
            for ns, values in zip(stamps, np.column_stack(imu).tolist(), strict=True):
                out.imu.send(out.raw_imu.encode(ns, *values))

    def _on_prediction(self, data: bytes) -> None:
        """The bridge's block prediction, received raw: fixed-layout fast path, full deserialisation otherwise."""
        if self.iterate or self.phase != Phase.RUNNING or not self.in_crossing:
            return
        try:
            ns, pred = self.wire.decode_prediction(data, min(self.block_steps, max(self.last_step - self.step, 1)))
            if self.last_loads is not None and self.clock.step_of_ns(ns) == self.last_loads[0] > 0:
                self._resend()                          # the bridge did not get the loads: send them again
                return
            first = self.clock.expect_step(ns, self.step + 1)
            if first + pred.n_steps - 1 > self.last_step:
                raise RejectedMessageError('wheel_count', f'a block of {pred.n_steps} steps from step {first} runs '
                                                          f'past the last step {self.last_step}')
        except OtherSessionError as exc:
            self.ignore(topics.CONTACT_PREDICTION, exc)
            return
        except RejectedMessageError as exc:
            self.reject(topics.CONTACT_PREDICTION, exc)
            return
        pred = BlockPrediction(first, *(getattr(pred, f) for f in (
            'w_free', 'wd_free', 'A_w', 'A_v', 'phi', 'phi_v', 'lag_w', 'lag_v')))
        r, rd = self._track(first, pred.n_steps)[3:]
        sol = self.blocks.solve(pred, r, rd)
        self._count_iterations(sol.iterations)
        self._advance(first, sol)

    def _advance(self, first: int, sol: BlockSolution) -> None:
        self.step = first + sol.Q.shape[0] - 1
        self._publish_block(first, sol)
        if self.step >= self.last_step:
            self.phase = Phase.FINISHING         # until the bridge's next crossing_start (or end of the run)

    def _count_iterations(self, iterations: np.ndarray) -> None:
        """Tally the contact iterations of solved steps (one count per step, negative: not converged)."""
        it = np.abs(iterations)
        self.iterations_total += int(it.sum())
        self.iterations_max = max(self.iterations_max, int(it.max(initial=0)))
        self.not_converged += int(np.count_nonzero(iterations < 0))

    # ------------------------------------------------------------------ iterated exchange
    def _response(self, w: np.ndarray, wd: np.ndarray, r: np.ndarray, rd: np.ndarray, step: int,
                  commit: bool) -> np.ndarray:
        """Compressive loads the vehicles exert for a prescribed deck motion (w, w') under the wheels.

        ``VehicleStepper.solve`` with zero contact flexibility; without ``commit`` the stepper state is
        restored afterwards (a trial).
        """
        st = self.stepper
        saved = (st.y.copy(), st.F.copy(), st.step, st.last_iterations)
        zero = np.zeros((self.n_wheels, self.n_wheels))
        q = st.solve(ContactPrediction(step, w, wd, zero, zero), r, rd)
        if not commit:
            st.y, st.F, st.step, st.last_iterations = saved
        return q

    def _on_trial_state(self, msg: JointState) -> None:
        if not self.iterate or self.phase != Phase.RUNNING:
            return
        try:
            self.wire.check_session(msg.header.frame_id)
        except OtherSessionError as exc:
            self.ignore(topics.TRIAL_CONTACT_STATE, exc)
            return
        try:
            step = self.clock.expect_step(msg.header.stamp, self.step + 1)
            w, wd, q_used = read_joint_state(msg, self.wheels, ('position', 'velocity', 'effort'))
        except RejectedMessageError as exc:
            self.reject(topics.TRIAL_CONTACT_STATE, exc)
            return
        r, rd = self._track(step, 1)[3:, 0]
        q_resp = self._response(w, wd, r, rd, step, commit=False)
        residual = q_resp - q_used
        self._trial_count += 1
        scale = max(float(np.max(np.abs(self.vehicle.static_load))), 1e-300)
        converged = float(np.max(np.abs(residual), initial=0.0)) <= float(self.values['iterate_tol']) * scale
        if converged or self._trial_count >= int(self.values['iterate_max']):
            q = self._response(w, wd, r, rd, step, commit=True)
            self._count_iterations(np.array([self._trial_count if converged else -self._trial_count]))
            self._trial_count = 0
            self._aitken = None
            st = self.stepper
            self._advance(step, BlockSolution(q[None], st.y[None], st.F[None], np.array([st.last_iterations])))
            return
        omega = self._aitken_factor(residual)
        self.pub_trial.publish(self.tpl_trial.fill(ns_from_time(msg.header.stamp), effort=q_used + omega * residual))
        self.last_send_wall = time.monotonic()

    def _aitken_factor(self, residual: np.ndarray) -> float:
        """Aitken Δ² relaxation factor of the fixed-point iteration on the contact loads."""
        relax = float(self.values['iterate_relax'])
        if self._aitken is None:
            omega = relax
        else:
            prev, prev_omega = self._aitken
            diff = residual - prev
            denom = float(diff @ diff)
            omega = -prev_omega * float(prev @ diff) / denom if denom > 0 else prev_omega
            omega = float(np.clip(omega, -2.0, 2.0)) if np.isfinite(omega) else relax
        self._aitken = (residual.copy(), omega)
        return omega

    # ------------------------------------------------------------------ completion, faults
    def _complete(self, final: bool = False) -> None:
        """The crossing is over: finish, or (live with a trigger) wait for the next crossing."""
        self.in_crossing = False
        if self.more_crossings and not final:
            self.phase = Phase.RUNNING
            self._publish_diagnostics()
            return
        self.phase = Phase.DONE
        self._publish_diagnostics()
        self.finish(self.fault)

    def _check_bridge_present(self, now: float) -> None:
        """Between crossings: a bridge gone from the graph (killed, or given up without a word) for
        ``peer_timeout`` ends this node with a fault; it never waits for a crossing that cannot come."""
        if now - self.bridge_checked_wall < 1.0:
            return
        self.bridge_checked_wall = now
        if missing_peers(self, publishers=[(topics.CROSSING_START, 'bridge_node')], subscribers=[]):
            self.bridge_gone_wall = self.bridge_gone_wall or now
            if now - self.bridge_gone_wall > float(self.values['peer_timeout']):
                self.fault = f'bridge_node lost: gone from the graph for {self.values["peer_timeout"]:g} s ' \
                             f'while waiting for a crossing'
                self.get_logger().error(self.fault)
                self._complete(final=True)
        else:
            self.bridge_gone_wall = None

    def _watchdog(self) -> None:
        now = time.monotonic()
        v = self.values
        if self.start_subscription is None:
            self._subscribe_to_starts()
        if self.phase == Phase.WAITING_PEERS:
            missing = missing_peers(self, publishers=[(topics.CONTACT_PREDICTION, 'bridge_node'),
                                                      (topics.CROSSING_START, 'bridge_node')],
                                    subscribers=[(self.pub_positions, 'bridge_node')])
            self.await_peers(missing, 'bridge_node', 'start bridge_node', lambda: None)
            return
        if not self.in_crossing:                   # waiting for the bridge to start a crossing
            self.last_send_wall = now
            self._check_bridge_present(now)
            return
        if self.phase == Phase.RUNNING and now - max(self.last_send_wall, self.last_resend_wall) > topics.RESEND_S:
            self._resend()
        # before the bridge's first reply it may still be waiting for the monitor: allow peer_timeout; after the
        # last step, the end of the run comes at once, the next crossing whenever the next vehicle arrives
        timeout = float(v['step_timeout']) if self.step > 0 else float(v['peer_timeout'])
        waits = self.phase == Phase.RUNNING or (self.phase == Phase.FINISHING and not self.more_crossings)
        if waits and now - self.last_send_wall > timeout:
            what = 'end of the run (crossing_start)' if self.phase == Phase.FINISHING else \
                f'reply for step {self.step + 1}'
            msg = f'bridge_node lost: no {what} within {timeout:g} s'
            self.get_logger().error(msg)
            self.phase = Phase.DONE
            self._publish_diagnostics()
            self.finish(msg)

    def _resend(self) -> None:
        """Send the last positions and loads again (the bridge drops exact duplicates)."""
        if self.last_horizon is not None:
            self.pub_positions.publish(self.last_horizon)
        if self.last_loads is not None:
            self.pub_loads.publish(self.last_loads[1])
        self.last_resend_wall = time.monotonic()
        self.resent += 1

    def _publish_diagnostics(self) -> None:
        step = max(self.step, 0)
        self.publish_node_status(step, {'exchange': self.values['exchange'], 'session': self.session,
                                        'block_steps': self.block_steps, 'resent': self.resent,
                                        'iterations_mean': f'{self.iterations_total / max(step, 1):.3f}',
                                        'iterations_max': self.iterations_max,
                                        'not_converged_steps': self.not_converged,
                                        **sent_counts([s for out in self.outputs for s in (out.position, out.imu)])})


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``vehicle_node``."""
    return run_node_main(VehicleNode, args)


if __name__ == '__main__':
    exit_now(main())
