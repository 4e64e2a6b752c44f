"""flow_beta tuned to a target entropy of the sampler, as SAC tunes its temperature (Haarnoja et al., 2018b).

exp_return's F is a soft Q-function in reward units at inverse temperature beta: the sampler draws
a with density proportional to exp(beta f(s, a)), and the outflow's log-mean-exp over uniform child
actions is the soft value with an entropy bonus of 1/beta (SAC's alpha) relative to the uniform
measure. A fixed beta of 100 leaves the sampler at a differential entropy of about -3.8 nats on
Reacher's 2-D box, narrower than SAC's target of -dim(A) = -2 (docs/learning.md, "The sampler's
entropy"). The tuner measures the entropy of the sampling distribution the agent actually uses (M
uniform candidates, a softmax of beta f over them) on the states of each fresh episode and takes a
dual-ascent step on log beta, SAC's temperature loss with alpha = 1/beta:

    log beta <- log beta + beta_lr * steps * (H - H_target)

so a sampler wider than the target sharpens (beta up) and a narrower one widens (beta down).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from winflow_ros.flownets.acting import torch_seed
from winflow_ros.flownets.networks import FlowEnsemble, FlowNetwork, matmul_precision

# log beta stays in [log 1e-2, log 1e6]: far outside anything useful, only so a runaway cannot overflow.
_LOG_BETA_BOUNDS = (math.log(1e-2), math.log(1e6))


def sampler_entropy(
    flow: FlowNetwork | FlowEnsemble, obs: torch.Tensor, action_dim: int, candidates: int, beta: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """Differential entropy (nats) of the sampler at each state of obs (N, S): a tensor (N,).

    The sampler picks one of M uniform candidates on [-1, 1]^A with probability p_i = softmax(beta f)_i,
    which for large M draws from the density exp(beta f) / Z. Its entropy is estimated by the
    candidates' discrete entropy, minus log M, plus log 2^A (the box's volume): uniform weights give
    the uniform density's A log 2, and all weight on one candidate gives A log 2 - log M.
    """
    with torch.inference_mode():
        actions = torch.rand((obs.shape[0], candidates, action_dim), generator=generator) * 2.0 - 1.0
        log_weights = torch.log_softmax(beta * flow(obs.unsqueeze(1), actions), dim=-1)
        discrete = -(log_weights.exp() * log_weights).sum(-1)
        return discrete - math.log(candidates) + action_dim * math.log(2.0)


class BetaTuner:
    """The tuned flow_beta (its log), a dual-ascent step per episode, and its own candidates' generator."""

    def __init__(self, beta: float, seed: np.random.SeedSequence) -> None:
        self.log_beta = math.log(beta)
        self.last_entropy: float | None = None
        self._generator = torch.Generator().manual_seed(torch_seed(seed))

    @property
    def beta(self) -> float:
        return math.exp(self.log_beta)

    def update(self, flow: FlowNetwork | FlowEnsemble, obs: np.ndarray, action_dim: int, config: Any,
               precision: str) -> float:
        """One step on log beta from the sampler's mean entropy on obs (an episode's states); that entropy."""
        with matmul_precision(precision):
            entropy = float(sampler_entropy(flow, torch.from_numpy(obs), action_dim, config.candidate_actions,
                                            self.beta, self._generator).mean())
        target = config.flow_target_entropy * action_dim
        step = config.flow_beta_lr * len(obs) * (entropy - target)
        self.log_beta = min(max(self.log_beta + step, _LOG_BETA_BOUNDS[0]), _LOG_BETA_BOUNDS[1])
        self.last_entropy = entropy
        return entropy

    def state_dict(self) -> dict[str, Any]:
        return {"log_beta": self.log_beta, "last_entropy": self.last_entropy, "generator": self._generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.log_beta = float(state["log_beta"])
        self.last_entropy = None if state["last_entropy"] is None else float(state["last_entropy"])
        self._generator.set_state(state["generator"])
