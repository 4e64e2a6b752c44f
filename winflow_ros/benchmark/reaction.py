"""sac_reaction's parts: the flows' reaction replayed on SB3 SAC at a flow run's detections (issue 18's honesty row).

What carries over from WINFlowNets' reaction (winflow_ros/flownets/adaptation.py): a share of every batch
drawn from the transitions since the detection's change point (ReactingReplayBuffer), and, where the flow
run re-initialised F's output layer, SAC's output layers re-initialised at the same env step
(reset_output_layers, from ReactionResetCallback). G's warm-up has no counterpart in SAC.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from winflow_ros.benchmark.spec import ReplayReaction
from winflow_ros.flownets.flow_update import reinitialise


class ReactingReplayBuffer(ReplayBuffer):
    """SB3's replay buffer that, while a replayed reaction is on, draws its share of every batch from the
    transitions since the change point (uniformly from all of them otherwise, exactly as ReplayBuffer does).

    The env step is the number of stored transitions (one env, a buffer that never fills), so the
    transition of env step k sits at index k - 1 and those after change step c are indices c and up.
    """

    reaction: ReplayReaction

    @classmethod
    def from_buffer(cls, buffer: ReplayBuffer, reaction: ReplayReaction) -> ReactingReplayBuffer:
        """A copy of a plain SB3 replay buffer (its transitions and position) that reacts."""
        if buffer.full or buffer.optimize_memory_usage or buffer.n_envs != 1:
            raise ValueError("a reacting replay buffer needs one env, no memory optimisation and a buffer that never fills")
        reacting = cls(buffer.buffer_size, buffer.observation_space, buffer.action_space, buffer.device,
                       n_envs=1, handle_timeout_termination=buffer.handle_timeout_termination)
        for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            setattr(reacting, name, getattr(buffer, name).copy())
        reacting.pos = buffer.pos
        reacting.reaction = reaction
        return reacting

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
        window = self.reaction.window(self.pos)
        if window is None:
            return super().sample(batch_size, env=env)
        start, share = window
        recent = int(round(share * batch_size))
        indices = np.concatenate([np.random.randint(start, self.pos, size=recent),
                                  np.random.randint(0, self.pos, size=batch_size - recent)])
        return self._get_samples(indices, env=env)


def output_layers(model: Any) -> list[torch.nn.Module]:
    """SAC's output layers: the actor's mean and log-std heads and each critic's last linear layer."""
    return [model.actor.mu, model.actor.log_std] + [q_net[-1] for q_net in model.critic.q_networks]


def reset_output_layers(model: Any, layers: str, seed: int) -> None:
    """What FlowUpdate.reset does to F, done to SAC: re-initialise its output layers ("last") or every linear
    layer of its actor and critics ("all") from `seed`, copy the critics to their targets and drop Adam's
    moments of the re-initialised weights (the entropy coefficient is kept)."""
    if layers == "last":
        chosen = output_layers(model)
    elif layers == "all":
        chosen = [m for net in (model.actor, model.critic) for m in net.modules() if isinstance(m, torch.nn.Linear)]
    else:
        raise ValueError(f"layers to re-initialise: last or all, got {layers!r}")
    reinitialise(chosen, [model.actor.optimizer, model.critic.optimizer], seed)
    model.critic_target.load_state_dict(model.critic.state_dict())


class ReactionResetCallback(BaseCallback):
    """Re-initialises the model's output layers where the replayed flow run re-initialised F's.

    The flows reset after the episode that ended at the detection's env step d, before their next update;
    SB3 calls _on_step after an env step, before storing and training on it, so the call at step d + 1 sees
    exactly d transitions stored and trained on. Seeded by (seed, d) through `seed_of`.
    """

    def __init__(self, reaction: ReplayReaction, seed_of: Callable[[int], int]) -> None:
        super().__init__()
        self._resets = reaction.reset_steps
        self._seed_of = seed_of

    def _on_step(self) -> bool:
        detected = self.num_timesteps - 1
        if detected in self._resets:
            reset_output_layers(self.model, self._resets[detected], self._seed_of(detected))
        return True
