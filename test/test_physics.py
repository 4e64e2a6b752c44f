"""ReacherPhysics against gymnasium's Reacher-v5 (real MuJoCo): model, seeded reset, stepping, bad actions."""
from pathlib import Path

import gymnasium
import gymnasium.envs.mujoco
import mujoco
import numpy as np
import pytest

from sim_bridge.arm import FRAME_SKIP
from sim_bridge.physics import MODEL_PATH, ArmState, ReacherPhysics


def integration_state(physics: ReacherPhysics) -> np.ndarray:
    """Everything mj_step integrates from: time, qpos, qvel, act, warm start, ctrl, applied forces."""
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(physics.model, spec))
    mujoco.mj_getState(physics.model, physics.data, state, spec)
    return state


def test_model_is_gymnasiums_reacher_with_its_step():
    assert MODEL_PATH.is_file()
    assert MODEL_PATH.parent.parent == Path(gymnasium.envs.mujoco.__file__).resolve().parent
    physics = ReacherPhysics(seed=0)
    assert physics.model.opt.timestep == 0.01 and FRAME_SKIP == 2
    assert physics.control_dt == pytest.approx(0.02)
    assert physics.JOINT_NAMES == ("joint0", "joint1") and physics.n_actuators == 2
    before = physics.state().time
    physics.step((0.0, 0.0))
    assert physics.state().time == pytest.approx(before + 0.02)


@pytest.mark.parametrize("seed", [0, 1, 123])
def test_reset_reproduces_reacher_v5_reset_model(seed):
    reference = gymnasium.make("Reacher-v5").unwrapped
    physics = ReacherPhysics(seed=seed)
    for episode in range(3):
        reference.reset(seed=seed if episode == 0 else None)
        if episode:
            physics.reset()
        # Whole qpos/qvel (arm and target slide joints) equal to the bit: same RNG draws in the same order.
        np.testing.assert_array_equal(physics.data.qpos, reference.data.qpos)
        np.testing.assert_array_equal(physics.data.qvel, reference.data.qvel)
        state = physics.state()
        np.testing.assert_allclose(state.target[:2], reference.data.qpos[2:], rtol=0, atol=1e-15)
        np.testing.assert_array_equal(state.fingertip, reference.get_body_com("fingertip"))
        assert np.linalg.norm(state.target[:2]) < 0.2
    reference.close()


def test_reset_seed_reseeds_and_none_continues():
    physics = ReacherPhysics(seed=7)
    first = physics.state()
    second = physics.reset()
    assert not np.array_equal(first.target, second.target)
    again = physics.reset(seed=7)
    np.testing.assert_array_equal(again.qpos, first.qpos)
    np.testing.assert_array_equal(again.target, first.target)
    np.testing.assert_array_equal(physics.reset().target, second.target)


def test_state_readout_and_monotonic_time():
    physics = ReacherPhysics(seed=0)
    state = physics.state()
    assert isinstance(state, ArmState)
    assert state.qpos.shape == state.qvel.shape == state.joint_torque.shape == (2,)
    assert state.fingertip.shape == state.target.shape == (3,)
    assert state.time == 0.0
    np.testing.assert_array_equal(state.joint_torque, [0.0, 0.0])
    times = [state.time]
    for _ in range(3):
        times.append(physics.step((0.5, -0.5)).time)
    times.append(physics.reset().time)
    times.append(physics.step((0.0, 0.0)).time)
    # A reset takes one control step of sim time, so every state has a later stamp than the one before.
    np.testing.assert_allclose(np.diff(times), 0.02, rtol=0, atol=1e-12)
    # The state is a copy: stepping does not change a state already read.
    saved = state.qpos.copy()
    physics.step((1.0, 1.0))
    np.testing.assert_array_equal(state.qpos, saved)


def test_joint_torque_is_gear_times_command_and_commands_are_clamped():
    physics = ReacherPhysics(seed=0)
    np.testing.assert_array_equal(physics.step((0.25, -0.5)).joint_torque, [50.0, -100.0])
    np.testing.assert_array_equal(physics.step((3.0, -7.0)).joint_torque, [200.0, -200.0])
    np.testing.assert_array_equal(physics.data.ctrl, [1.0, -1.0])

    clamped, in_range = ReacherPhysics(seed=4), ReacherPhysics(seed=4)
    for _ in range(5):
        a, b = clamped.step((5.0, -1e9)), in_range.step((1.0, -1.0))
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.qvel, b.qvel)


@pytest.mark.parametrize(
    "action, reason",
    [
        ((np.nan, 0.0), "finite"),
        ((0.0, np.inf), "finite"),
        ((-np.inf, 0.0), "finite"),
        ((0.1,), "2 values"),
        ((0.1, 0.2, 0.3), "2 values"),
        ((), "2 values"),
        ([[0.1, 0.2]], "2 values"),
        (None, "2 values"),
        (("a", "b"), "2 numbers"),
        (({}, 1.0), "2 numbers"),
    ],
)
def test_bad_action_raises_and_changes_nothing(action, reason):
    physics = ReacherPhysics(seed=0)
    physics.step((0.3, -0.2))
    before = integration_state(physics)
    with pytest.raises(ValueError, match=reason):
        physics.step(action)
    np.testing.assert_array_equal(integration_state(physics), before)


def test_link_points_are_the_models_forward_kinematics():
    """arm.link_points (the markers' and the clip's arm) is where MuJoCo puts the elbow and the fingertip."""
    from sim_bridge.arm import link_points

    physics = ReacherPhysics(seed=2)
    rng = np.random.default_rng(2)
    for _ in range(40):
        state = physics.step(rng.uniform(-1, 1, 2))
        mujoco.mj_kinematics(physics.model, physics.data)  # body positions of the state's own qpos
        bodies = [physics.data.xpos[physics.model.body(name).id] for name in ("body0", "body1", "fingertip")]
        assert np.allclose(link_points(state.qpos), bodies, atol=1e-12)
