"""What the online loop is given: the node parameters it reads and the graph it talks to.

The policy node implements ControlPorts with its publishers and its reset client (the tests with
lists), and owns the one OnlineSettings that every part of the loop reads; it updates the runtime
fields after a parameter set, so the parts see a change at their next use.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from winflow_common.graph import AdaptationRecord, EpisodeRecord
from winflow_ros.env import task


class ControlPorts(Protocol):
    """What the loop needs of the graph."""

    def send_command(self, action: np.ndarray) -> None: ...

    def request_reset(self, seed: int | None = None) -> bool:
        """Ask the sim for a reset without waiting (the answer comes to on_reset_done); False if it is not there."""

    def abandon_reset(self) -> None:
        """Forget the reset request in flight (its answer, if any, is ignored)."""

    def publish_episode(self, record: EpisodeRecord, training_return: float | None) -> None: ...

    def publish_phase(self, phase: str) -> None: ...

    def publish_adaptation(self, record: AdaptationRecord) -> None: ...

    def log(self, level: str, message: str) -> None:
        """level: info, warning or error."""


@dataclass
class OnlineSettings:
    """The node parameters the loop reads; the node updates the runtime ones after a parameter set."""

    realtime: bool
    sim_timeout: float  # wall s without a state before the sim counts as gone
    eval_every_episodes: int = 20  # dual training episodes between two evaluation rounds (0: none)
    eval_episodes: int = 5  # episodes of a round, on the fixed targets of reset seeds eval_seed + i
    eval_seed: int = task.EVAL_SEED
    log_every_episodes: int = 10
    checkpoint_every_episodes: int = 0
    checkpoint_path: Path = Path("winflow_policy.ckpt")
