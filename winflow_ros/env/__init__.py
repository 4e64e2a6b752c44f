"""The task, ROS-free: the 10-value observation and the Reacher-v5 reward (task.py) and the Gymnasium env over the arm."""
