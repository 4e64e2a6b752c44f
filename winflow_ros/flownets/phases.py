"""The variants' table and the phases: where a phase's transitions go and when the phase changes.

Phases (docs/learning.md, "Phases and variants"):
- winflownets: "warmup" for warmup_steps env steps (uniform actions; G trains after each episode, its
  learning rate ramped linearly from retrieval_lr_start to retrieval_lr), then "dual" (F samples
  actions; F and G train after each episode from the one shared buffer).
- cflownets: "pretrain" collects pretrain_steps uniform transitions into G's own data set (not counted
  in env_steps), trains G for pretrain_updates updates and freezes it; then "dual" with F training only.
- winflownets_v1: "dual" from the first step.
- winflownets_v2: as winflownets, but G trains only on the warm-up buffer and F only on the
  dual-phase buffer.
A phase changes only at an episode end (the first one at or past the step budget), so an episode is
never split between two behaviours. The dual phase's updates are the agent's (agent.py).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from winflow_ros.flownets.retrieval_update import RetrievalUpdate

PHASES = ("pretrain", "warmup", "dual")


@dataclass(frozen=True)
class Variant:
    """What sets a variant apart (docs/learning.md, "Variants"); the agent reads nothing else of its name."""

    first_phase: str  # "warmup" (uniform actions, G alone), "dual" (F and G from the first step) or "pretrain"
    separate_retrieval_buffer: bool  # G trains from a buffer of its own, not F's
    warmup_feeds_retrieval_only: bool  # warm-up transitions go to G's buffer (and the dual ones to F's)
    description: str


VARIANT_TABLE: dict[str, Variant] = {
    "winflownets": Variant("warmup", False, False, "warm-up, then F and G train together from one shared buffer"),
    "cflownets": Variant("pretrain", True, False,
                         "G pretrained on a data set of its own, then frozen; F trains from its own buffer"),
    "winflownets_v1": Variant("dual", False, False, "no warm-up: F and G train together from the first step"),
    "winflownets_v2": Variant("warmup", True, True, "G trains on the warm-up buffer only, F on the dual-phase one"),
}
VARIANTS = tuple(VARIANT_TABLE)


class PhaseSchedule:
    """The agent's phase, where its transitions go, and the warm-up's and pretrain's episode ends."""

    def __init__(self, variant: Variant, warmup_steps: int) -> None:
        self.variant = variant
        self.phase = variant.first_phase
        if self.phase == "warmup" and warmup_steps == 0:
            self.phase = "dual"

    @property
    def acts_uniformly(self) -> bool:
        """True while training actions are uniform (warm-up and pretrain)."""
        return self.phase != "dual"

    @property
    def collects_for_retrieval(self) -> bool:
        """True while this phase's transitions go to G's buffer rather than F's."""
        return self.phase == "pretrain" or (self.phase == "warmup" and self.variant.warmup_feeds_retrieval_only)

    def end_episode(
        self, config: Any, env_steps: int, pretrain_env_steps: int, episode_length: int, retrieval: RetrievalUpdate,
    ) -> dict[str, float | None] | None:
        """Run the pretrain's or warm-up's G updates of an episode just closed and change phase when due.

        Returns {"retrieval_loss", "retrieval_lr"} (the learning rate G trained with), or None in the
        dual phase, whose updates the agent runs.
        """
        if self.phase == "pretrain":
            loss = None
            if pretrain_env_steps >= config.pretrain_steps:
                retrieval.set_lr(config.retrieval_lr)
                loss = retrieval.train(config.pretrain_updates, config)
                retrieval.freeze()
                self.phase = "dual"
            return {"retrieval_loss": loss, "retrieval_lr": retrieval.lr}
        if self.phase == "warmup":
            # The ramp's position is the step count at the episode's start: the first updates use retrieval_lr_start.
            progress = (env_steps - episode_length) / config.warmup_steps
            start, target = config.retrieval_lr_start, config.retrieval_lr
            retrieval.set_lr(start + (target - start) * min(1.0, progress))
            loss = retrieval.train(config.retrieval_updates_per_episode, config)
            ramped_lr = retrieval.lr
            if env_steps >= config.warmup_steps:
                self.phase = "dual"
                retrieval.set_lr(config.retrieval_lr)
            return {"retrieval_loss": loss, "retrieval_lr": ramped_lr}
        return None

    def load(self, phase: str) -> None:
        """Resume in a phase of a checkpoint."""
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}")
        self.phase = phase
