"""The ROS-free online control core: the policy node's loop, the fault injector's schedule, TensorBoard telemetry."""
