# Parameters of the fault_injector node (winflow_ros/nodes/fault_injector_node.py); reference: docs/nodes.md.
#   ros2 run winflow_ros fault_injector --ros-args --params-file config/fault_injector.yaml
#   ros2 param set /fault_injector fault actuator_damage
fault_injector:
  ros__parameters:
    fault: "none"            # none | actuator_damage | reduced_rom | actuator_damage+reduced_rom
    actuator_damage:
      scale: 0.25            # gain factor of the damaged actuators, (0, 1]
      actuators: [0, 1]      # damaged actuator indices (0 drives joint0, 1 drives joint1)
    reduced_rom:
      joint: joint1          # joint0 | joint1
      range: [-1.5, 1.5]     # rad, lo < hi, inside the joint's own range (joint1: [-3, 3])
    sim_node: reacher_sim    # sim node whose parameters carry the fault (read-only)
    adopt_sim_fault: true    # with fault none at start-up, keep the fault the sim already has (read-only)
    # Timed switches for experiments, '<trigger>:<fault>' with t=<sim s> or step=<control periods>:
    # schedule: ["t=60.0:actuator_damage", "step=6000:none"]
