"""Test-session setup: DDS on loopback, a ROS domain of this session's own, one torch thread.

Runs before any test module imports rclpy, so every node in this process and every child
process (which inherits os.environ) discovers only peers of this test session.
"""
import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
if "WINFLOW_TEST_DOMAIN_ID" in os.environ:
    os.environ["ROS_DOMAIN_ID"] = os.environ["WINFLOW_TEST_DOMAIN_ID"]
else:
    # 1..200 from the pid: parallel test sessions on one machine do not share a graph.
    os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 200)

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - torch is a hard requirement, only guards collection
    pass
