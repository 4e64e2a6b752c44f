"""flow_beta tuned to a target entropy of the sampler (temperature.py): the estimate, the step, the agent."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from winflow_ros.env.gym_env import make_env
from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig
from winflow_ros.flownets.networks import FlowNetwork
from winflow_ros.flownets.temperature import BetaTuner, sampler_entropy
from winflow_ros.flownets.trainer import run_episode

SMALL = WINFlowNetsConfig(
    flow_hidden=16, retrieval_hidden=16, retrieval_layers=2, candidate_actions=64, flow_actions=4,
    flow_updates_per_episode=2, flow_batch_size=32, retrieval_batch_size=32, retrieval_updates_per_episode=2,
    buffer_capacity=1000, warmup_steps=100, seed=3,
)


class Bowl(torch.nn.Module):
    """f(s, a) = -|a - c|^2 with a fixed peak c: a known sampler density for the estimate."""

    def __init__(self, centre: tuple[float, float]) -> None:
        super().__init__()
        self.centre = torch.tensor(centre)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return -((action - self.centre) ** 2).sum(-1) + 0.0 * state.sum(-1)


def test_sampler_entropy_is_log_volume_when_flat_and_a_gaussians_when_peaked():
    generator = torch.Generator().manual_seed(0)
    flat = sampler_entropy(Bowl((0.0, 0.0)), torch.zeros(3, 4), 2, 256, 0.0, generator)
    assert flat.shape == (3,) and torch.allclose(flat, torch.full((3,), 2 * math.log(2.0)))
    # exp(beta f) with f = -|a|^2 is a Gaussian of variance 1 / (2 beta) per axis, well inside the box at beta 50.
    beta = 50.0
    peaked = sampler_entropy(Bowl((0.0, 0.0)), torch.zeros(4, 4), 2, 20_000, beta, generator)
    gaussian = 2 * 0.5 * math.log(2 * math.pi * math.e / (2 * beta))
    assert peaked.mean().item() == pytest.approx(gaussian, abs=0.05)


def test_the_tuner_sharpens_a_wide_sampler_and_widens_a_narrow_one():
    config = WINFlowNetsConfig(flow_beta_tuning=True, candidate_actions=2000, flow_beta_lr=1e-3, flow_target_entropy=-1.0)
    states = np.zeros((50, 4), dtype=np.float32)
    wide = BetaTuner(1.0, np.random.SeedSequence(0))        # beta 1: nearly uniform, entropy about 2 log 2 > -2
    entropy = wide.update(Bowl((0.0, 0.0)), states, 2, config, "ieee")
    assert entropy > -2.0
    assert wide.log_beta == pytest.approx(1e-3 * 50 * (entropy + 2.0)) and wide.beta > 1.0
    narrow = BetaTuner(1e4, np.random.SeedSequence(0))      # beta 1e4: a peak far below -2 nats
    entropy = narrow.update(Bowl((0.0, 0.0)), states, 2, config, "ieee")
    assert entropy < -2.0 and narrow.beta < 1e4 and narrow.last_entropy == entropy


def test_repeated_steps_bring_the_sampler_to_its_target():
    config = WINFlowNetsConfig(flow_beta_tuning=True, candidate_actions=4000, flow_beta_lr=2e-3, flow_target_entropy=-1.0)
    tuner = BetaTuner(1.0, np.random.SeedSequence(1))
    states = np.zeros((50, 4), dtype=np.float32)
    for _ in range(200):
        tuner.update(Bowl((0.2, -0.3)), states, 2, config, "ieee")
    # The Gaussian's entropy is -2 nats at variance exp(-2) / (2 pi e) per axis: beta = 1 / (2 variance).
    assert tuner.beta == pytest.approx(math.pi * math.e * math.exp(2.0), rel=0.1)


def test_an_agent_tunes_beta_only_when_asked_and_trains_and_samples_at_the_tuned_one():
    env = make_env()
    fixed = WINFlowNetsAgent(SMALL, 10, 2)
    tuned = WINFlowNetsAgent(SMALL.replace(flow_beta_tuning=True, flow_beta_lr=0.01), 10, 2)
    for episode in range(4):
        plain = run_episode(env, fixed, seed=episode)
        result = run_episode(env, tuned, seed=episode)
    assert "flow_beta" not in plain.losses and fixed.flow_beta == SMALL.flow_beta == fixed.sampling_scale
    assert result.phase == "dual" and result.losses["sampler_entropy"] < 2 * math.log(2.0)
    assert tuned.flow_beta != SMALL.flow_beta and tuned.sampling_scale == tuned.flow_beta
    assert tuned.beta_tuner.last_entropy == result.losses["sampler_entropy"]
    # Until beta first moves, the runs are the same (the tuner's candidates come from a stream of their own):
    # the warm-up's 100 steps and the first dual episode, sampled at the starting beta; then they part.
    actions = fixed.flow_buffer.state_dict()["action"], tuned.flow_buffer.state_dict()["action"]
    assert np.array_equal(actions[0][:150], actions[1][:150]) and not np.array_equal(actions[0], actions[1])


def test_the_tuning_switch_is_fixed_on_a_built_agent_and_needs_the_soft_loss():
    agent = WINFlowNetsAgent(SMALL, 10, 2)
    with pytest.raises(ValueError, match="flow_beta_tuning cannot change"):
        agent.config = SMALL.replace(flow_beta_tuning=True)
    agent.config = SMALL.replace(flow_target_entropy=-0.5, flow_beta_lr=1e-3)   # read at every step
    with pytest.raises(ValueError, match="flow_beta_tuning needs flow_reward 'exp_return'"):
        SMALL.replace(flow_beta_tuning=True, flow_reward="exp_dense")
    with pytest.raises(ValueError, match="flow_target_entropy must be a float in"):
        SMALL.replace(flow_target_entropy=1.0)
