# Parameters of the reacher_sim node (sim_bridge/sim_node.py); reference: docs/nodes.md.
#   ros2 run winflow_ros sim_node --ros-args --params-file config/sim.yaml
reacher_sim:
  ros__parameters:
    mode: lockstep           # lockstep (one control step per command) | realtime (timer at rate_hz)
    rate_hz: 50.0            # realtime: control steps per wall second, [1, 1000]; 50 = real time
    seed: 0                  # arm pose and target seed, [0, 2^31 - 1]
    command_timeout: 0.5     # realtime watchdog: wall s without a valid command -> zero torque, [0.01, 60]
    republish_period: 0.5    # lockstep heartbeat: wall s between re-publications of an idle state, [0.01, 60]
    marker_rate_hz: 5.0      # arm_markers (MarkerArray for RViz / Foxglove) per wall s, [0, 100]; 0: none
    # Fault state (the fault_injector sets these at runtime): one gain scale per actuator in (0, 1],
    # and per joint [lo, hi] inside its own range. joint0 is unlimited by default (its default is
    # the empty list, which a parameter file cannot hold, so it is left out here).
    actuator_scale: [1.0, 1.0]
    joint_range:
      joint1: [-3.0, 3.0]
