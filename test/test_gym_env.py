"""ReacherFaultEnv against gymnasium.make("Reacher-v5"), and faults as options (real MuJoCo)."""
import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sim_bridge.faults import FaultError, FaultSpec
from winflow_ros.env.gym_env import ReacherFaultEnv, make_env
from winflow_ros.env.task import EPISODE_STEPS


def assert_same_observation(ours: np.ndarray, theirs: np.ndarray) -> None:
    # Target xy: gymnasium reads the slide joints' qpos, we the target body's position; equal to ~1e-17.
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 42])
def test_observations_rewards_and_time_limit_equal_reacher_v5(seed):
    reference = gymnasium.make("Reacher-v5")
    env = ReacherFaultEnv()
    reference.action_space.seed(seed)
    for episode in range(3):
        episode_seed = seed if episode == 0 else None
        theirs, _ = reference.reset(seed=episode_seed)
        ours, info = env.reset(seed=episode_seed)
        assert_same_observation(ours, theirs)
        assert info["fault"] == "none" and info["distance"] > 0
        for step in range(EPISODE_STEPS):
            action = reference.action_space.sample()
            theirs, their_reward, their_terminated, their_truncated, their_info = reference.step(action)
            ours, reward, terminated, truncated, info = env.step(action)
            assert_same_observation(ours, theirs)
            assert reward == pytest.approx(their_reward, rel=1e-12, abs=1e-12)
            assert info["distance"] == pytest.approx(-their_info["reward_dist"], rel=1e-12)
            assert (terminated, truncated) == (their_terminated, their_truncated)
            assert truncated == (step == EPISODE_STEPS - 1)
    reference.close()


def test_constructor_seed_is_the_first_reset_seed():
    reference = gymnasium.make("Reacher-v5")
    first, _ = reference.reset(seed=9)
    second, _ = reference.reset()
    env = make_env(seed=9)
    assert_same_observation(env.reset()[0], first)
    assert_same_observation(env.reset()[0], second)
    assert_same_observation(ReacherFaultEnv().reset(seed=9)[0], first)
    # make_env seeds the action space as well, so sampled actions repeat.
    np.testing.assert_array_equal(make_env(seed=3).action_space.sample(), make_env(seed=3).action_space.sample())
    reference.close()


# Reacher-v5's own observation space is unbounded too; the checker warns about that by design.
@pytest.mark.filterwarnings("ignore:.*Box observation space .*infinity")
def test_spaces_and_gymnasium_env_checker():
    env = ReacherFaultEnv()
    assert env.observation_space.shape == (10,) and env.observation_space.dtype == np.float64
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    check_env(env, skip_render_check=True)


def test_fault_as_reset_option_persists_over_resets():
    env = ReacherFaultEnv()
    _, info = env.reset(seed=0, options={"fault": "actuator_damage"})
    assert info["fault"] == "actuator_damage" and env.fault == FaultSpec("actuator_damage")
    assert env.physics.actuator_scales == (0.25, 0.25)
    env.step(np.ones(2, np.float32))
    np.testing.assert_array_equal(env.physics.state().joint_torque, [50.0, 50.0])
    _, info = env.reset()  # no option: the fault stays
    assert info["fault"] == "actuator_damage"
    spec = FaultSpec("reduced_rom", joint_range=(-0.5, 0.5))
    _, info = env.reset(options={"fault": spec})
    assert info["fault"] == "reduced_rom" and env.physics.actuator_scales == (1.0, 1.0)
    assert env.physics.joint_ranges["joint1"] == (-0.5, 0.5)
    env.reset(options={"fault": "none"})
    assert env.physics.joint_ranges == {"joint0": None, "joint1": None}


def test_fault_in_constructor_and_make_env():
    env = make_env(fault="actuator_damage+reduced_rom", seed=1)
    _, info = env.reset()
    assert info["fault"] == "actuator_damage+reduced_rom"
    assert env.physics.actuator_scales == (0.25, 0.25) and env.physics.joint_ranges["joint1"] == (-1.5, 1.5)


def test_set_fault_mid_episode_keeps_the_episode_going():
    healthy, faulted = ReacherFaultEnv(seed=4), ReacherFaultEnv(seed=4)
    healthy.reset()
    faulted.reset()
    action = np.array([0.8, -0.6], np.float32)
    for _ in range(20):
        healthy.step(action)
        faulted.step(action)
    faulted.set_fault("actuator_damage")
    truncations = []
    for _ in range(EPISODE_STEPS - 20):
        obs_h, *_ = healthy.step(action)
        obs_f, _, _, truncated, info = faulted.step(action)
        truncations.append(truncated)
        assert info["fault"] == "actuator_damage"
    assert truncations[-1] and not any(truncations[:-1])  # the step count carried on over the switch
    assert not np.allclose(obs_h, obs_f)


def test_bad_fault_or_action_is_refused_and_changes_nothing():
    env = ReacherFaultEnv(fault="reduced_rom", seed=0)
    obs, _ = env.reset()
    with pytest.raises(FaultError, match="unknown fault 'snapped'"):
        env.set_fault("snapped")
    with pytest.raises(FaultError, match="outside"):
        env.reset(options={"fault": FaultSpec("actuator_damage", scale=3.0)})
    assert env.fault.name == "reduced_rom" and env.physics.joint_ranges["joint1"] == (-1.5, 1.5)
    state = env.physics.state()
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="2 values"):
        env.step(np.zeros(3))
    np.testing.assert_array_equal(env.physics.state().qpos, state.qpos)
    assert state.time == env.physics.state().time
    with pytest.raises(FaultError):
        ReacherFaultEnv(fault="nope")
