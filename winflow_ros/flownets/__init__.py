"""WINFlowNets learning core (PyTorch, no ROS, no Gymnasium): config, networks, buffer, losses, agent, checkpoints.

The benchmark, the policy node and the tests use this surface (docs/architecture.md, "Learning core API").
"""
from winflow_ros.flownets.acting import FlowActor
from winflow_ros.flownets.agent import WINFlowNetsAgent
from winflow_ros.flownets.checkpoint import CheckpointError
from winflow_ros.flownets.config import FLOW_REWARDS, RUNTIME_FIELDS, VARIANTS, WINFlowNetsConfig
from winflow_ros.flownets.phases import PHASES

__all__ = ["FLOW_REWARDS", "PHASES", "RUNTIME_FIELDS", "VARIANTS", "CheckpointError", "FlowActor", "WINFlowNetsAgent", "WINFlowNetsConfig"]
