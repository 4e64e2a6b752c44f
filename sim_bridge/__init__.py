"""sim_bridge: the Reacher-v5 MuJoCo arm with runtime faults (pure core, Gymnasium env, ROS sim node)."""
