"""Launch the twin's nodes in one namespace with a params file (ROS 2 Jazzy, ``launch_ros``).

    ros2 launch vbi_twin twin.launch.py scenario:=/path/scenario.yaml namespace:=lab \
        params_file:=/path/twin.params.yaml summary_path:=/tmp/summary.json

The field mode (live on ROS time, one crossing per vehicle, compared with the site's IMUs):

    ros2 launch vbi_twin twin.launch.py scenario:=/path/site.yaml namespace:=site trigger:=auto \
        external_imus:=/site/imu/mid=midspan,/site/imu/quarter=quarter_span estimator:=true \
        record:=/data/site_bag events_path:=/data/events.jsonl summary_path:=/data/summary.json

Arguments (every one declared in :data:`ARGUMENTS`): ``scenario``, ``namespace``, ``params_file``,
``summary_path``; ``trigger`` ('' co-simulation, ``auto`` or a topic of stamped messages: live, the monitor
role taken by ``live_events_node``), ``max_events``, ``event_tail``; ``external_imus`` (``TOPIC=SENSOR``,
comma-separated); ``estimator`` (``true``: also ``estimator_node`` on the external IMUs); ``record`` (a
rosbag2 directory), ``events_path`` (the append-only event log). Defaults: the installed
``config/lab_beam.yaml`` and ``config/twin.params.yaml``, namespace ``lab_beam``. Each node gets the
params file, then what the arguments set: the later wins, as with ``--params-file ... -p`` on the command
line. ``vbi-twin twin`` does the same without ``launch_ros`` (and adds the session id, the output folder
and the exit status); see docs/ros.md.
"""

from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription

#: The node executables (console scripts of setup.py), started in this order (co-simulation).
NODES = ('monitor_node', 'vehicle_node', 'bridge_node')
#: With a trigger the monitor's role is taken by this executable; with ``estimator:=true`` this one is added.
TRIGGER_MONITOR = 'live_events_node'
ESTIMATOR = 'estimator_node'

#: (name, default, description) of every launch argument ('' defaults that need the package share are filled
#: in by generate_launch_description).
ARGUMENTS = (
    ('scenario', '', 'scenario YAML file (default: the installed lab beam)'),
    ('namespace', 'lab_beam', 'ROS namespace of the twin'),
    ('params_file', '', 'ROS 2 params file of the nodes (default: the installed twin.params.yaml)'),
    ('summary_path', '', 'monitor summary JSON (empty: none)'),
    ('trigger', '', "'' co-simulation; 'auto' or a topic of stamped messages: live, one crossing per vehicle"),
    ('max_events', '0', 'with a trigger: stop after this many vehicles (0: until stopped)'),
    ('event_tail', '5.0', 'with a trigger: free vibration compared after each crossing, s'),
    ('external_imus', '', 'external IMUs, TOPIC=SENSOR,TOPIC=SENSOR (scenario sensor names)'),
    ('estimator', 'false', 'true: also run estimator_node on the external IMUs'),
    ('record', '', 'record the twin and the sensors to this rosbag2 directory (empty: none)'),
    ('events_path', '', 'with a trigger: append-only event log, one JSON line per vehicle (empty: none)'),
)


def _nodes(context, share):
    """The nodes for the given argument values (evaluated at launch time)."""
    arg = {name: LaunchConfiguration(name).perform(context) for name, _, _ in ARGUMENTS}
    scenario = arg['scenario'] or PathJoinSubstitution([share, 'config', 'lab_beam.yaml']).perform(context)
    params_file = arg['params_file'] or PathJoinSubstitution([share, 'config', 'twin.params.yaml']).perform(context)
    pairs = [item.split('=', 1) for item in arg['external_imus'].split(',') if item.strip()]
    topics, sensors = [t.strip() for t, _ in pairs], [s.strip() for _, s in pairs]
    common = {'scenario': scenario}
    trigger = arg['trigger'].strip()
    if trigger:
        common.update(trigger=trigger, max_events=int(arg['max_events']), event_tail=float(arg['event_tail']))
    monitor = {**common, 'summary_path': arg['summary_path'], 'record_bag': arg['record'],
               'events_path': arg['events_path']}
    if topics:
        monitor.update(external_imu_topics=topics, external_imu_sensors=sensors)
    bridge = {**common, 'realtime': bool(trigger)}
    nodes = []
    for name in NODES:
        executable = TRIGGER_MONITOR if name == 'monitor_node' and trigger else name
        values = {'monitor_node': monitor, 'bridge_node': bridge}.get(name, common)
        nodes.append(Node(package='vbi_twin', executable=executable, name=name, namespace=arg['namespace'],
                          parameters=[params_file, values], output='screen'))
    if arg['estimator'].lower() in ('true', '1', 'yes') and topics:
        nodes.append(Node(package='vbi_twin', executable=ESTIMATOR, name=ESTIMATOR, namespace=arg['namespace'],
                          parameters=[params_file, {'scenario': scenario, 'imu_topics': topics,
                                                    'imu_sensors': sensors}], output='screen'))
    return nodes


def generate_launch_description() -> LaunchDescription:
    share = FindPackageShare('vbi_twin')
    arguments = [DeclareLaunchArgument(name, default_value=default, description=text)
                 for name, default, text in ARGUMENTS]
    return LaunchDescription(arguments + [OpaqueFunction(function=_nodes, args=[share])])
