# diagnostic_aggregator analyzers for the twin's /diagnostics (ROS 2 Jazzy):
#   ros2 run diagnostic_aggregator aggregator_node --ros-args \
#       --params-file install/vbi_twin/share/vbi_twin/config/diagnostics.params.yaml
# Every status name of the twin is "<namespace>/<what>" (lab_beam/monitor: DAF, lab_beam/bridge_node, ...):
# the analyzers below group them by role for every twin on the domain; to group one twin, add an analyzer
# with startswith: ['<namespace>/'] (e.g. 'lab_beam/'). Names and levels: docs/ros.md, "Monitor outputs".
analyzers:
  ros__parameters:
    path: VBI twin
    monitor:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Monitor
      contains: ['/monitor: ']
    bridge:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Bridge
      contains: ['/bridge_node']
    vehicle:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Vehicle
      contains: ['/vehicle_node']
    estimator:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Estimator
      contains: ['/estimator']
    events:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Events
      contains: ['/event ']
