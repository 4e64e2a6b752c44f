"""The Reacher-v5 arm's fixed facts, in one place for every layer (no ROS, no MuJoCo).

ReacherPhysics checks the loaded model against them, so they cannot drift from gymnasium's XML.
"""
from __future__ import annotations

# The arm joints and their ranges in the model (None: unlimited), in actuator order.
JOINT_LIMITS: dict[str, tuple[float, float] | None] = {"joint0": None, "joint1": (-3.0, 3.0)}
JOINT_NAMES: tuple[str, ...] = tuple(JOINT_LIMITS)
N_ACTUATORS = len(JOINT_NAMES)  # one motor per joint: the action size
TIMESTEP = 0.01  # s, MuJoCo step of the model
FRAME_SKIP = 2  # MuJoCo steps per control step, as Reacher-v5
CONTROL_PERIOD = TIMESTEP * FRAME_SKIP  # s of sim time per control step
