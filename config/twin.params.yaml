# ROS 2 parameters of the vbi_twin nodes (docs/ros.md lists every parameter with its range).
#   python -m vbi_twin.ros.bridge_node --ros-args --params-file config/twin.params.yaml -p scenario:=...
#   (or `ros2 run vbi_twin bridge_node ...`), likewise vehicle_node and monitor_node.
# Precedence is rcl's: within the wildcard sections (`/**`, `/**/name`) the later file or `-p` wins, so a
# `-p name:=value` given after this file overrides it; a section with a node's fully qualified name
# (`/lab/monitor_node:`) beats every wildcard section. This file keeps every tunable under `/**` and only
# what is per node (use_sim_time) under `/**/<node>`, so it applies in any namespace
# (`-r __ns:=/lab`) and any later `-p` overrides it. `vbi-twin twin --params-file` validates it first.
/**:
  ros__parameters:
    scenario: config/lab_beam.yaml   # scenario YAML (path; relative to the working directory)
    speed: 0.0                       # m/s; 0 = the scenario's speed
    exchange: flexibility            # flexibility (one round trip per step) | iterate (over DDS)
    peer_timeout: 15.0               # s wall: wait for the other nodes at start-up
    step_timeout: 2.0                # s wall: a peer silent this long within a step is lost
    exit_when_done: true             # leave after the crossing (co-simulation)
    diagnostics_period: 0.5          # s wall, every node
    await_subscribers: []            # bridge_node, vehicle_node: hold step 0 until each topic has a subscriber
    # bridge_node
    realtime: false                  # pace to the wall clock (live twin)
    realtime_factor: 1.0             # simulated s per wall s when realtime
    wait_for_monitor: true           # hold step 0 until monitor_node subscribes
    batch_steps: 100                 # steps per bridge/state_batch message
    clock_decimation: 10             # /clock every N steps
    state_decimation: 10             # bridge/contact_state, bridge/modal_state every N steps
    field_decimation: 50             # bridge/deck_field every N steps
    imu_decimation: 10               # bridge/imu/<sensor> every N steps
    # vehicle_node
    position_horizon: 100            # steps of contact points per vehicle/wheel_positions message
    output_decimation: 10            # vehicle/position, vehicle/imu every N steps
    iterate_tol: 1.0e-10             # iterate exchange: |ΔQ| <= tol · max static load
    iterate_max: 50
    iterate_relax: 0.5               # initial Aitken relaxation
    # monitor_node (summary_path, plot_path, history_path, record_bag: empty = none, the default)
    daf_warn: 1.3                    # running DAF levels on /diagnostics
    daf_error: 1.6
    stale_warn: 0.25                 # s: input lag (simulation time) or silence (wall time)
    stale_error: 1.0
    mismatch_warn: 0.3               # NRMSE external IMU vs virtual IMU
    mismatch_error: 0.6
    external_gravity: 9.80665        # m/s², +g on z in the external IMUs (REP 145)
    external_time_offset: 0.0        # s subtracted from external stamps

/**/bridge_node:
  ros__parameters:
    use_sim_time: false              # the bridge owns /clock

# The vehicle and monitor read no ROS time in a co-simulation (their stamps are k·dt from the crossing
# start, their timers wall timers): without use_sim_time they take no /clock, which would cost every
# /clock message a delivery and a callback in each. Set it true to follow a replayed bag's /clock (live).
/**/vehicle_node:
  ros__parameters:
    use_sim_time: false

/**/monitor_node:
  ros__parameters:
    use_sim_time: false
