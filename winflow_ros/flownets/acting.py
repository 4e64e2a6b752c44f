"""Acting: one action from F's flows, and an actor that acts with a copy of F while another thread trains."""
from __future__ import annotations

import copy
from typing import Any, Protocol

import numpy as np
import torch

from winflow_ros.flownets.losses import FLOW_LOSSES
from winflow_ros.flownets.networks import FlowEnsemble, FlowNetwork, matmul_precision
from winflow_common.validation import finite_vector


class ActingSource(Protocol):
    """What an actor copies from the agent (WINFlowNetsAgent): F, the phase's sampling and the precision."""

    flow: FlowNetwork | FlowEnsemble
    greedy_flow: FlowNetwork | FlowEnsemble
    action_dim: int
    config: Any
    acts_uniformly: bool
    sampling_scale: float
    precision: str


def torch_seed(sequence: np.random.SeedSequence) -> int:
    """A torch generator seed from a numpy SeedSequence (63 bits)."""
    return int(sequence.generate_state(1, np.uint64)[0] >> np.uint64(1))


def log_flow_scale(config: Any) -> float:
    """log F = scale x F's output: flow_beta for exp_return (outputs in reward units), else 1 (log-flows)."""
    return FLOW_LOSSES[config.flow_reward].log_flow_scale(config)


REFINE_HALF_WIDTH = 1.0  # the greedy refinement's box around the best candidate, in candidate spacings


def select_action(
    flow: FlowNetwork | FlowEnsemble,
    obs: np.ndarray,
    action_dim: int,
    candidates: int,
    scale: float,
    uniform: bool,
    deterministic: bool,
    generator: torch.Generator,
    precision: str,
    refine: int = 0,
) -> np.ndarray:
    """One action in [-1, 1]^A for state obs (F's products at `precision`, networks.matmul_precision).

    uniform (warm-up, pretrain, unless deterministic): a uniform action, which is what picking one of
    M uniform candidates uniformly gives. Otherwise M uniform candidates a_i, then the argmax of
    F(s, a_i) (deterministic) or a draw with P(a_i) proportional to the flow F(s, a_i), i.e.
    softmax_i of the log-flows scale x F's output. refine (deterministic only): that many more
    candidates uniform in a box of REFINE_HALF_WIDTH candidate spacings (2 / M^(1/A)) around the
    argmax, which is kept unless one of them has a larger flow: the precision of far more uniform
    candidates near the maximum, at refine / M of the cost (refine 0 draws exactly what it drew before).
    """
    if uniform and not deterministic:
        return (torch.rand(action_dim, generator=generator) * 2.0 - 1.0).numpy()
    with torch.inference_mode(), matmul_precision(precision):
        state = torch.from_numpy(obs).unsqueeze(0)
        candidate_actions = torch.rand((candidates, action_dim), generator=generator) * 2.0 - 1.0
        log_flows = flow(state, candidate_actions)
        if not deterministic:
            index = int(torch.multinomial(torch.softmax(scale * log_flows, dim=0), 1, generator=generator))
            return candidate_actions[index].numpy().copy()
        index = int(torch.argmax(log_flows))
        best, best_flow = candidate_actions[index], log_flows[index]
        if refine > 0:
            half_width = REFINE_HALF_WIDTH * 2.0 / candidates ** (1.0 / action_dim)
            nearby = (best + (torch.rand((refine, action_dim), generator=generator) * 2.0 - 1.0) * half_width).clamp(-1.0, 1.0)
            nearby_flows = flow(state, nearby)
            if bool(nearby_flows.max() > best_flow):
                best = nearby[int(torch.argmax(nearby_flows))]
        return best.numpy().copy()


class FlowActor:
    """A copy of the agent's flow network with its own generator, for acting while another thread trains.

    act() only reads the network it holds; sync_from() builds a fresh copy and swaps it in with one
    reference assignment, so acting never sees a half-copied network. Call sync_from from the thread
    that trains (between updates), act from the acting thread.
    """

    def __init__(self, agent: ActingSource, seed: np.random.SeedSequence) -> None:
        self._generator = torch.Generator().manual_seed(torch_seed(seed))
        self._action_dim = agent.action_dim
        self.sync_from(agent)

    def sync_from(self, agent: ActingSource) -> None:
        """Take the agent's current flow network (and the one greedy actions take), phase and candidate count."""
        flow = copy.deepcopy(agent.flow).requires_grad_(False)
        greedy = flow if agent.greedy_flow is agent.flow else copy.deepcopy(agent.greedy_flow).requires_grad_(False)
        self._flow, self._greedy, self._uniform, self._scale = flow, greedy, agent.acts_uniformly, agent.sampling_scale
        self._candidates, self._refine = agent.config.candidate_actions, agent.config.greedy_refine_actions
        self._precision = agent.precision

    def act(self, obs: Any, deterministic: bool = False) -> np.ndarray:
        """As WINFlowNetsAgent.act, with the network of the last sync_from."""
        flow, uniform, scale = self._greedy if deterministic else self._flow, self._uniform, self._scale
        state = finite_vector("obs", obs, flow.state_dim, np.float32)
        return select_action(
            flow, state, self._action_dim, self._candidates, scale, uniform, deterministic, self._generator,
            self._precision, self._refine,
        )
