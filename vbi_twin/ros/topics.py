"""Topic names and QoS profiles of the twin: the wire contract between the three nodes.

All names are relative (so ``--ros-args -r __ns:=/lab`` moves the whole twin) except ``/clock`` and
``/diagnostics``, which ROS tools expect at the root. The lock-step exchange (prediction, loads, wheel
positions) is RELIABLE with a deep history so no step is ever overwritten; streamed outputs use a deep
RELIABLE history in co-simulation (the monitor must see every step) and ``qos_profile_sensor_data``
for external sensors.
"""

from __future__ import annotations

import re

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

# --- lock-step exchange (one round trip per step) -------------------------------------------------
WHEEL_POSITIONS = 'vehicle/wheel_positions'        # PointCloud2 (step, x, y, vx) for a horizon of steps
CONTACT_PREDICTION = 'bridge/contact_prediction'   # JointState free response + flexibility, t_{k+1}
WHEEL_LOADS = 'vehicle/wheel_loads'                # JointState x, ẋ, P (N down), stamp t_k
# --- iterated exchange (the baseline the one-round-trip exchange is measured against) ------------
CROSSING_START = 'bridge/crossing_start'          # JointState event index, more: the vehicle starts a crossing
TRIGGER = 'live/trigger'                          # std_msgs/Header: entry instant of a vehicle (live, triggered)
EVENTS = 'monitor/events'                         # DiagnosticArray: one event's comparison (live, triggered)
TRIAL_LOADS = 'vehicle/trial_loads'                # JointState trial P_{k+1}, stamp t_{k+1}
TRIAL_CONTACT_STATE = 'bridge/trial_contact_state'  # JointState w, ẇ under the trial loads, t_{k+1}
# --- bridge outputs --------------------------------------------------------------------------------
CONTACT_STATE = 'bridge/contact_state'             # JointState w, ẇ (convective term incl.), P
MODAL_STATE = 'bridge/modal_state'                 # JointState mode_1..: ξ, ξ̇, ξ̈
STATE_BATCH = 'bridge/state_batch'                 # PointCloud2, one row per step: modal state, loads
DECK_FIELD = 'bridge/deck_field'                   # PointCloud2 at the FE nodes (x, y, z=w, vz, az)
IMU_PREFIX = 'bridge/imu/'                         # sensor_msgs/Imu per scenario IMU
STRAIN_PREFIX = 'bridge/strain/'                   # geometry_msgs/Vector3Stamped per strain gauge (vector.x m/m)
DISPLACEMENT_PREFIX = 'bridge/displacement/'       # geometry_msgs/PointStamped per displacement sensor (point.z m)
CLOCK = '/clock'                                   # rosgraph_msgs/Clock, owned by the bridge
# --- vehicle outputs -------------------------------------------------------------------------------
VEHICLE_POSITION = 'vehicle/position'              # PointStamped, reference point of vehicle 0
VEHICLE_IMU = 'vehicle/imu'                        # Imu at the body centre of mass of vehicle 0
# --- monitor outputs -------------------------------------------------------------------------------
DAF = 'monitor/daf'                                # JointState: name = point, position = running DAF
DIAGNOSTICS = '/diagnostics'                       # diagnostic_msgs/DiagnosticArray

DECK_FRAME = 'deck'                                # x along the deck from its left end, z up


def virtual_imu_topic(sensor_name: str) -> str:
    """Relative topic of the twin's virtual IMU at one scenario sensor (``bridge/imu/<sensor>``)."""
    return IMU_PREFIX + sensor_name


def deck_sensor_topic(kind: str, sensor_name: str) -> str:
    """Relative topic of a scenario sensor of ``kind``: ``bridge/imu/<s>``, ``bridge/strain/<s>``,
    ``bridge/displacement/<s>``."""
    return {'imu': IMU_PREFIX, 'strain': STRAIN_PREFIX, 'displacement': DISPLACEMENT_PREFIX}[kind] + sensor_name


def twin_namespace(name: str) -> str:
    """A ROS namespace from a scenario name: ``'Lab beam 2'`` → ``'/lab_beam_2'`` (lowercase, ``[a-z0-9_]``,
    never starting with a digit; REP 144)."""
    token = re.sub(r'[^a-z0-9_]+', '_', name.lower()).strip('_') or 'twin'
    return '/' + (f'twin_{token}' if token[0].isdigit() else token)


def vehicle_topic(base: str, vehicle_index: int, vehicle_name: str) -> str:
    """Per-vehicle topic: vehicle 0 keeps the documented name, vehicle i > 0 gets ``vehicle/<name>_<i>/``."""
    if vehicle_index == 0:
        return base
    leaf = base.split('/', 1)[1]
    return f'vehicle/{vehicle_name}_{vehicle_index}/{leaf}'


def bag_qos(profile: QoSProfile):
    """The rosbags ``Qos`` record of an rclpy profile, for a bag's ``offered_qos_profiles``."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def span(duration) -> QosTime:
        sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
        return QosTime(sec, nsec)

    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)), durability=QosDurability(int(profile.durability)),
               deadline=span(profile.deadline), lifespan=span(profile.lifespan),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=span(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


#: Wall s without a reply after which a lock-step message is sent again (a lost sample of the reliable
#: exchange would wait for the DDS heartbeat, seconds); the receiver drops exact duplicates.
RESEND_S = 0.5
#: Lock-step exchange: nothing may be dropped or overwritten (depth ≫ the one message in flight). 1000, not
#: 100: with two twins' messages on one topic (a shared namespace) 100 lost a block in 3 of 5 trials, 1000 in
#: none of 6.
EXCHANGE_QOS = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                          reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
#: Twin outputs (state, IMUs, DAF): reliable and deep so the monitor sees every step of a fast run.
STATE_QOS = QoSProfile(depth=2000, history=HistoryPolicy.KEEP_LAST,
                       reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
#: /clock: ROS's own default for the clock topic subscription is compatible with this.
CLOCK_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                       reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
#: Crossing start: latched (the last one reaches a node whose subscription matches late), reliable.
START_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: /diagnostics as diagnostic_updater publishes it.
DIAGNOSTICS_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE)
#: External (measured or replayed) IMU streams as IMU drivers publish them: sensor data (best effort, depth 5).
SENSOR_QOS = qos_profile_sensor_data
#: Reading an external IMU stream (monitor, live events, estimator) and the replay's IMU publishers: best
#: effort and volatile like sensor data, so any driver matches, but 1000 samples deep (7.8 s at 128 Hz, 1 s
#: at 1 kHz) instead of 5 (39 ms at 128 Hz): a monitor busy longer than that under load (its first state
#: batches) lost up to 79 replayed samples from a 5-deep queue before it took them.
SENSOR_STREAM_QOS = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                               reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
