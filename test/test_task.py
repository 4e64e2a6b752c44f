"""Task layer: Reacher-v5 observation and reward from arrays and from duck-typed ROS-like messages."""
import math
from types import SimpleNamespace

import gymnasium
import numpy as np
import pytest

from sim_bridge.physics import ReacherPhysics
from winflow_ros.env import task


def joint_state(names, positions, velocities):
    """A sensor_msgs/JointState look-alike (the task layer must not need ROS)."""
    return SimpleNamespace(name=list(names), position=list(positions), velocity=list(velocities), effort=[])


def point_stamped(x, y, z):
    return SimpleNamespace(header=SimpleNamespace(frame_id="world"), point=SimpleNamespace(x=x, y=y, z=z))


def test_observation_layout():
    obs = task.observation([0.5, -1.0], [2.0, -3.0], [0.1, -0.15, 0.01], [0.2, 0.05, 0.01])
    expected = [
        math.cos(0.5), math.cos(-1.0), math.sin(0.5), math.sin(-1.0),
        0.1, -0.15, 2.0, -3.0, 0.2 - 0.1, 0.05 - (-0.15),
    ]
    np.testing.assert_allclose(obs, expected, rtol=0, atol=1e-15)
    assert obs.shape == (task.OBSERVATION_SIZE,) and obs.dtype == np.float64


def test_reward_is_minus_distance_minus_squared_action():
    reward, distance = task.reward([0.3, 0.4, 0.01], [0.0, 0.0, 0.01], [0.5, -1.0])
    assert distance == pytest.approx(0.5, abs=1e-15)
    assert reward == pytest.approx(-0.5 - 1.25, abs=1e-15)
    assert task.distance([0.3, 0.4, 0.01], [0.0, 0.0, 0.01]) == distance
    # A float32 action is squared in float32, exactly as gymnasium's reacher_v5.py does.
    action = np.array([0.1, 0.7], np.float32)
    expected = -distance - np.square(action).sum()
    assert task.reward([0.3, 0.4, 0.01], [0.0, 0.0, 0.01], action)[0] == expected


def test_reward_is_computed_from_the_state_after_the_step_as_reacher_v5():
    reference = gymnasium.make("Reacher-v5")
    reference.reset(seed=11)
    physics = ReacherPhysics(seed=11)
    action = np.array([1.0, -0.4], np.float32)
    _, their_reward, *_ = reference.step(action)
    after = physics.step(action)
    assert task.reward(after.fingertip, after.target, action)[0] == their_reward
    reference.close()


@pytest.mark.parametrize(
    "call, reason",
    [
        (lambda: task.observation([0.0], [0.0, 0.0], [0, 0, 0], [0, 0, 0]), "qpos must have 2 values"),
        (lambda: task.observation([0.0, math.nan], [0.0, 0.0], [0, 0, 0], [0, 0, 0]), "qpos must be finite"),
        (lambda: task.observation([0.0, 0.0], [0.0, math.inf], [0, 0, 0], [0, 0, 0]), "qvel must be finite"),
        (lambda: task.observation([0.0, 0.0], [0.0, 0.0], [0, 0], [0, 0, 0]), "target must have 3 values"),
        (lambda: task.reward([0, 0, 0], [0, 0, 0], [0.0, 0.0, 0.0]), "action must have 2 values"),
        (lambda: task.reward([0, 0, "x"], [0, 0, 0], [0.0, 0.0]), "fingertip must be 3 numbers"),
        (lambda: task.reward([0, 0, 0], [0, 0, 0], [math.nan, 0.0]), "action must be finite"),
    ],
)
def test_bad_arrays_raise_value_error(call, reason):
    with pytest.raises(ValueError, match=reason):
        call()


def test_observation_from_messages_orders_joints_by_name():
    physics = ReacherPhysics(seed=2)
    state = physics.step((0.4, -0.9))
    expected = task.observation(state.qpos, state.qvel, state.target, state.fingertip)
    # Joints in another order, among other joints, as a merged joint_states topic may carry them.
    message = joint_state(
        ["gripper", "joint1", "joint0"],
        [9.0, state.qpos[1], state.qpos[0]],
        [9.0, state.qvel[1], state.qvel[0]],
    )
    obs = task.observation_from_messages(message, point_stamped(*state.target), point_stamped(*state.fingertip))
    np.testing.assert_array_equal(obs, expected)


@pytest.mark.parametrize(
    "message, target, reason",
    [
        (joint_state(["joint0"], [0.0], [0.0]), point_stamped(0, 0, 0), r"lacks joint\(s\) \['joint1'\]"),
        (joint_state([], [], []), point_stamped(0, 0, 0), r"lacks joint\(s\) \['joint0', 'joint1'\]"),
        (joint_state(["joint0", "joint1"], [0.0, math.nan], [0.0, 0.0]), point_stamped(0, 0, 0), "qpos must be finite"),
        (joint_state(["joint0", "joint1"], [0.0, 0.0], [math.inf, 0.0]), point_stamped(0, 0, 0), "qvel must be finite"),
        (joint_state(["joint0", "joint1"], [0.0, 0.0], []), point_stamped(0, 0, 0), "2 names but 2 positions and 0 vel"),
        (joint_state(["joint0", "joint1"], [0.0, 0.0], [0.0, 0.0]), point_stamped(0, math.nan, 0), "target must be finite"),
        (joint_state(["joint0", "joint1"], [0.0, 0.0], [0.0, 0.0]), SimpleNamespace(x=0, y=0, z=0), "PointStamped-like"),
        (SimpleNamespace(name=["joint0", "joint1"]), point_stamped(0, 0, 0), "JointState-like"),
    ],
)
def test_observation_from_bad_messages_raises(message, target, reason):
    with pytest.raises(ValueError, match=reason):
        task.observation_from_messages(message, target, point_stamped(0.1, 0.0, 0.01))


def test_task_layer_imports_no_ros():
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import sys, winflow_ros.env.task, winflow_ros.env.gym_env\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosidl_runtime_py') or m.endswith('_msgs')]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


def test_zero_torque_return_is_the_measured_level() -> None:
    """task.ZERO_TORQUE_RETURN (the analysis's recovery floor) against zero torque on 200 fresh resets."""
    from winflow_ros.env.gym_env import make_env

    env = make_env(seed=0)
    returns = []
    for index in range(200):
        env.reset(seed=20_000 + index)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    # Standard error of 200 resets is about 0.33 (per-episode std 4.65).
    assert abs(np.mean(returns) - task.ZERO_TORQUE_RETURN) < 1.0


def test_zero_torque_on_the_fixed_evaluation_targets() -> None:
    """The benchmark's 10 evaluation episodes and the online rounds' first 5: deterministic resets, so
    task.ZERO_TORQUE_EVAL_RETURN and ZERO_TORQUE_ROUND_RETURN are these returns to their two decimals."""
    from winflow_ros.env.gym_env import make_env

    env = make_env(seed=0)
    returns = []
    for index in range(10):
        env.reset(seed=task.EVAL_SEED + index)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    assert round(float(np.mean(returns)), 2) == task.ZERO_TORQUE_EVAL_RETURN
    assert round(float(np.mean(returns[:5])), 2) == task.ZERO_TORQUE_ROUND_RETURN
