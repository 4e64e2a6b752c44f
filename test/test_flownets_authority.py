"""The actuators' authority (flownets/authority.py): the fitted effect of the action on the arm, against the arm's before."""
from __future__ import annotations

import numpy as np
import pytest

from winflow_ros.env.gym_env import make_env
from winflow_ros.flownets.adaptation import FaultMonitor
from winflow_ros.flownets.authority import AUTHORITY_RANGE, action_effect, authority, window_effect
from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.detector import DetectorSettings


def _linear_arm(rng: np.random.Generator, count: int, gain: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Transitions of a linear system whose action moves the state by gain * B a, with state-driven actions."""
    effect = np.array([[0.0, 0.5, -0.2, 0.0], [0.3, 0.0, 0.1, 0.4]])
    obs = rng.standard_normal((count, 4))
    action = np.clip(0.5 * obs[:, :2] + 0.5 * rng.uniform(-1, 1, (count, 2)), -1, 1)  # a policy of the state
    next_obs = obs + 0.1 * obs[:, ::-1] + gain * action @ effect + 0.01 * rng.standard_normal((count, 4))
    return obs, action, next_obs


def test_the_ratio_of_fitted_effects_reads_the_gain_of_a_linear_arm_and_is_clipped():
    rng = np.random.default_rng(0)
    nominal = action_effect(*_linear_arm(rng, 2_000, 1.0))
    assert nominal.shape == (2, 4)
    assert authority(action_effect(*_linear_arm(rng, 300, 0.25)), nominal) == pytest.approx(0.25, abs=0.01)
    assert authority(action_effect(*_linear_arm(rng, 300, 1.0)), nominal) == pytest.approx(1.0, abs=0.01)
    assert authority(action_effect(*_linear_arm(rng, 300, 2.0)), nominal) == AUTHORITY_RANGE[1]  # never shorter
    assert authority(-nominal, nominal) == AUTHORITY_RANGE[0]
    assert action_effect(*_linear_arm(rng, 27, 1.0)) is None  # 7 coefficients per value need 28 transitions


def _reacher(fault: str, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    env, rng = make_env(fault=fault, seed=seed), np.random.default_rng(seed)
    obs, _ = env.reset()
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    while len(rows) < steps:
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        next_obs, _, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, next_obs))
        obs = env.reset()[0] if terminated or truncated else next_obs
    return tuple(np.array(column) for column in zip(*rows))


def test_on_the_mujoco_arm_damage_reads_its_torque_scale_and_a_reduced_range_stays_near_one():
    nominal = action_effect(*_reacher("none", 2_000, 0))
    assert authority(action_effect(*_reacher("none", 500, 1)), nominal) == pytest.approx(1.0, abs=0.03)
    assert authority(action_effect(*_reacher("actuator_damage", 500, 1)), nominal) == pytest.approx(0.25, abs=0.03)
    assert 0.7 < authority(action_effect(*_reacher("reduced_rom", 500, 1)), nominal) <= 1.0


def _add(buffer: EpisodeReplayBuffer, rng: np.random.Generator, gain: float, count: int) -> None:
    for obs, action, next_obs in zip(*_linear_arm(rng, count, gain)):
        buffer.add(obs, action, 0.0, next_obs, 0.0, episode_end=False)


def test_window_effect_fits_the_stretch_before_the_newest_transitions():
    rng = np.random.default_rng(1)
    buffer = EpisodeReplayBuffer(1_000, 4, 2)
    _add(buffer, rng, 1.0, 600)
    _add(buffer, rng, 0.25, 200)
    before, since = window_effect(buffer, 200, 5_000), window_effect(buffer, 0, 200)  # at most what the buffer holds
    assert authority(since, before) == pytest.approx(0.25, abs=0.01)
    assert window_effect(buffer, 800, 100) is None and window_effect(buffer, 790, 100) is None  # too few rows


def test_the_arm_before_the_first_change_detection_is_fitted_at_it_and_never_again():
    rng, change = np.random.default_rng(2), {"kind": "change"}
    monitor, buffer = FaultMonitor(DetectorSettings()), EpisodeReplayBuffer(2_000, 4, 2)
    _add(buffer, rng, 1.0, 600)
    _add(buffer, rng, 0.25, 200)
    monitor.detections = [first := dict(change)]
    monitor._measure_authority(first, buffer, 200)
    nominal = monitor.nominal_effect.copy()
    assert first["authority"] == pytest.approx(0.25, abs=0.01)
    _add(buffer, rng, 0.5, 200)  # a second change: measured against the intact arm, not the mixture before it
    monitor.detections += [{"kind": "revert"}, second := dict(change)]
    monitor._measure_authority(second, buffer, 200)
    assert np.array_equal(monitor.nominal_effect, nominal) and second["authority"] == pytest.approx(0.5, abs=0.01)

    # A first detection with no data before its change point has no intact arm to compare with, and a later
    # detection does not take the changed arm for it (as a monitor restored from before the fit was kept).
    monitor, buffer = FaultMonitor(DetectorSettings()), EpisodeReplayBuffer(2_000, 4, 2)
    _add(buffer, rng, 0.25, 200)
    monitor.detections = [first := dict(change)]
    monitor._measure_authority(first, buffer, 200)
    assert monitor.nominal_effect is None and "authority" not in first
    _add(buffer, rng, 0.5, 600)
    monitor.detections.append(second := dict(change))
    monitor._measure_authority(second, buffer, 200)
    assert monitor.nominal_effect is None and "authority" not in second
