"""The Reacher-v5 arm's fixed facts, in one place for every layer (no ROS, no MuJoCo).

ReacherPhysics checks the loaded model against them, so they cannot drift from gymnasium's XML.
"""
from __future__ import annotations

import math

# The arm joints and their ranges in the model (None: unlimited), in actuator order.
JOINT_LIMITS: dict[str, tuple[float, float] | None] = {"joint0": None, "joint1": (-3.0, 3.0)}
JOINT_NAMES: tuple[str, ...] = tuple(JOINT_LIMITS)
N_ACTUATORS = len(JOINT_NAMES)  # one motor per joint: the action size
TIMESTEP = 0.01  # s, MuJoCo step of the model
FRAME_SKIP = 2  # MuJoCo steps per control step, as Reacher-v5
CONTROL_PERIOD = TIMESTEP * FRAME_SKIP  # s of sim time per control step

# Forward kinematics of the planar arm (reacher.xml; ReacherPhysics checks them against the model):
# joint0 at the base, joint1 LINK_LENGTHS[0] further along link0, the fingertip LINK_LENGTHS[1] further
# along link1, every body at height ARM_HEIGHT in the world frame.
LINK_LENGTHS: tuple[float, float] = (0.1, 0.11)
ARM_HEIGHT = 0.01  # m, z of the arm's bodies (body0's pos)


def link_points(qpos: tuple[float, float] | list[float]) -> tuple[tuple[float, float, float], ...]:
    """World positions of the base joint, the elbow joint and the fingertip for joint angles qpos (rad).

    For the arm's markers: what the fingertip topic (MuJoCo's own body position) reports, from the
    joint angles alone.
    """
    angle0, angle1 = float(qpos[0]), float(qpos[0]) + float(qpos[1])
    elbow = (LINK_LENGTHS[0] * math.cos(angle0), LINK_LENGTHS[0] * math.sin(angle0))
    tip = (elbow[0] + LINK_LENGTHS[1] * math.cos(angle1), elbow[1] + LINK_LENGTHS[1] * math.sin(angle1))
    return (0.0, 0.0, ARM_HEIGHT), (*elbow, ARM_HEIGHT), (*tip, ARM_HEIGHT)
