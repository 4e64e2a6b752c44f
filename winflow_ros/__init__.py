"""winflow_ros: adaptive ROS 2 control of a MuJoCo Reacher arm with WINFlowNets."""
