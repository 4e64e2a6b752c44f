"""The Reacher-v5 task: 10-value observation and per-step reward, from arrays or ROS-like messages.

No ROS import: message arguments are duck-typed (sensor_msgs/JointState-like `.name/.position/
.velocity`, geometry_msgs/PointStamped-like `.point.x/.y/.z`), so the policy node, the Gymnasium
env and the tests compute exactly the same numbers as gymnasium's reacher_v5.py.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sim_bridge.arm import JOINT_NAMES, N_ACTUATORS
from winflow_common.validation import finite_vector

EPISODE_STEPS = 50
# Mean dense return of zero torque over the reset distribution (targets and start poses): -11.84,
# standard error 0.15, over 1000 resets of ReacherFaultEnv (seeds 10000-10999). The level a policy
# must beat to control the arm at all; test_task.py re-measures it.
ZERO_TORQUE_RETURN = -11.8
# Evaluation episode i resets with EVAL_SEED + i: the same targets for every run, offline (the
# benchmark's 10 evaluation episodes) and online (the policy node's evaluation rounds, the first 5 of them).
EVAL_SEED = 1_000_000
# Zero torque on those fixed targets (test_task.py re-measures both): the benchmark's 10 evaluation
# episodes (the -10.4 of its tables and the README) and the online evaluation rounds' 5 targets. Their
# targets lie nearer the arm's rest pose than the reset distribution's average, so both sit above
# ZERO_TORQUE_RETURN, which the report draws and measures recovery against.
ZERO_TORQUE_EVAL_RETURN = -10.43  # EVAL_SEED + 0..9
ZERO_TORQUE_ROUND_RETURN = -8.70  # EVAL_SEED + 0..4
OBSERVATION_SIZE = 10
ACTION_SIZE = N_ACTUATORS  # one normalised torque per joint


def observation(
    qpos: Sequence[float], qvel: Sequence[float], target: Sequence[float], fingertip: Sequence[float]
) -> np.ndarray:
    """Reacher-v5 observation: cos q, sin q, target xy, dq, (fingertip - target) xy.

    qpos, qvel: the two arm joints (rad, rad/s); target, fingertip: world positions (x, y, z).
    """
    qpos = finite_vector("qpos", qpos, 2)
    qvel = finite_vector("qvel", qvel, 2)
    target = finite_vector("target", target, 3)
    fingertip = finite_vector("fingertip", fingertip, 3)
    return np.concatenate([np.cos(qpos), np.sin(qpos), target[:2], qvel, (fingertip - target)[:2]])


def distance(fingertip: Sequence[float], target: Sequence[float]) -> float:
    """|fingertip - target| in 3D, as gymnasium computes it (both bodies lie at z = 0.01)."""
    return float(np.linalg.norm(finite_vector("fingertip", fingertip, 3) - finite_vector("target", target, 3)))


def reward(fingertip: Sequence[float], target: Sequence[float], action: Sequence[float]) -> tuple[float, float]:
    """Reacher-v5 reward of one step, from the state after the step: (-|fingertip - target| - |a|^2, distance)."""
    tip_distance = distance(fingertip, target)
    checked_action = finite_vector("action", action, 2)
    # Squared in the action's own float precision (float32 from a Box space), as gymnasium does.
    control = np.asarray(action)
    if not np.issubdtype(control.dtype, np.floating):
        control = checked_action
    return -tip_distance - float(np.square(control).sum()), tip_distance


def _point(label: str, point_stamped: object) -> np.ndarray:
    try:
        point = point_stamped.point
        values = (point.x, point.y, point.z)
    except AttributeError as error:
        raise ValueError(f"{label} must be PointStamped-like (.point.x/.y/.z): {error}") from None
    return finite_vector(label, values, 3)


def observation_from_messages(joint_state: object, target_point: object, fingertip_point: object) -> np.ndarray:
    """Observation from a JointState-like and two PointStamped-like messages.

    Joints are taken by name (joint0, joint1), in any order and among other joints; ValueError if one
    is missing, a position or velocity is missing or not finite, or a point is not finite.
    """
    try:
        names = list(joint_state.name)
        positions = list(joint_state.position)
        velocities = list(joint_state.velocity)
    except AttributeError as error:
        raise ValueError(f"joint_state must be JointState-like (.name/.position/.velocity): {error}") from None
    missing = [joint for joint in JOINT_NAMES if joint not in names]
    if missing:
        raise ValueError(f"joint_state lacks joint(s) {missing}; it has {names}")
    indices = [names.index(joint) for joint in JOINT_NAMES]
    if max(indices) >= min(len(positions), len(velocities)):
        raise ValueError(
            f"joint_state has {len(names)} names but {len(positions)} positions and {len(velocities)} velocities"
        )
    return observation(
        [positions[i] for i in indices],
        [velocities[i] for i in indices],
        _point("target", target_point),
        _point("fingertip", fingertip_point),
    )
