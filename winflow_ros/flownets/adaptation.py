"""FaultMonitor: WINFlowNets notices a change of the arm from G's own error, and the reaction that follows.

Detection (always on in the dual phase): after every training episode the agent hands the monitor
the episode's transitions before G trains on them. Two CUSUM tests (detector.ChangeDetector) watch
- G's error on them, rising: the arm changed (a fault, or anything G no longer fits): "change";
- the error of a frozen copy of G taken at the last change (the model of the arm as it was before),
  falling back to where that copy fits: the arm returned to its earlier state (a repair): "revert".
Only a rise of the current error counts: a falling current error is G learning (after the start or
after a change), which is not a change of the arm; the frozen copy does not learn, so its error
falls only when the arm comes back.

Reaction (the `reaction` switch on): for `adapt_steps` env steps after a detection F's batches draw
`adapt_recent_fraction` of their transitions from those since the estimated change point (the
buffer keeps the older ones: what still holds, such as the target geometry and unaffected joints,
keeps being replayed), F takes `adapt_flow_updates_per_episode` updates per episode and G
`adapt_retrieval_updates` (a short G warm-up on the new arm), F's outflow copy follows at
`adapt_target_rate`, training actions are drawn at `adapt_sampling_temperature`, and with `adapt_replace_stale_edges`
a step from before the change has G's retrieved parents (of the new arm) as its inflow instead of
its observed, stale edge. From the detection until the next one, G's batches draw
`adapt_retrieval_recent_fraction` of their transitions from those since the change, so G stays the
model of the arm as it is (and the detector's baseline with it). What each part does is measured in
docs/learning.md ("Adapting to faults").
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch

from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.detector import ChangeDetector, Detection, DetectorSettings
from winflow_ros.flownets.losses.retrieval import retrieval_loss
from winflow_ros.flownets.networks import RetrievalNetwork, matmul_precision


@dataclass(frozen=True)
class BatchPlan:
    """How the updates after one episode sample and step: the reaction's settings, or the defaults."""

    recent_window: int      # transitions since the change point (0: uniform batches only)
    recent_fraction: float  # share of each F batch drawn from that window
    retrieval_recent_fraction: float  # share of each G batch drawn from it
    replace_stale_edges: bool  # steps older than the window: G's parents, not the observed edge, in F's inflow
    target_update_rate: float
    retrieval_updates: int
    flow_updates: int


def detector_settings(config: Any) -> DetectorSettings:
    """The CUSUM's constants from a WINFlowNetsConfig."""
    return DetectorSettings(threshold=config.detector_threshold, drift=config.detector_drift)


class FaultMonitor:
    """Change and revert tests on G's error, the detections so far, and the reaction's window.

    The agent calls three things, once per dual-phase episode: test_episode (before G trains on
    the episode), plan (how the updates after it sample and step) and sampling_scale (its training
    actions' log-flow scale); the detection and every reaction to it live here.
    """

    def __init__(self, settings: DetectorSettings) -> None:
        self.change = ChangeDetector(settings, "up")
        self.revert = ChangeDetector(settings, "down")
        self.reference: RetrievalNetwork | None = None  # G as it was at the last change
        self.detections: list[dict[str, Any]] = []
        # (env step, G's error) of every tested episode: the series a run's detector saw, so other
        # detector settings can be replayed on it offline (bench/bench_detector.py).
        self.signals: list[tuple[int, float]] = []
        self.reacting_from: int | None = None  # change point of the detection being reacted to
        self.reacting_until = 0                # env step the reaction ends at

    @staticmethod
    def retrieval_error(retrieval: RetrievalNetwork, obs: torch.Tensor, action: torch.Tensor,
                        next_obs: torch.Tensor) -> float:
        """G's mean squared parent error on these transitions (no gradient)."""
        with torch.no_grad():
            return float(retrieval_loss(retrieval, obs, action, next_obs))

    def test_episode(self, retrieval: RetrievalNetwork, buffer: EpisodeReplayBuffer, episode_length: int,
                     env_step: int, config: Any, precision: str) -> dict[str, Any] | None:
        """Test the episode just closed in buffer (not yet trained on); the detection record when a test fires."""
        obs, action, next_obs = buffer.last_transitions(episode_length)
        with matmul_precision(precision):
            return self.observe_episode(
                retrieval, torch.from_numpy(obs), torch.from_numpy(action), torch.from_numpy(next_obs),
                env_step, config.adapt_steps if config.reaction else 0,
            )

    def observe_episode(
        self, retrieval: RetrievalNetwork, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor,
        env_step: int, react_for: int,
    ) -> dict[str, Any] | None:
        """Test one episode's transitions (before G trains on them); the detection record when a test fires.

        react_for: env steps of reaction to start on a detection (0: detect only).
        """
        current = self.retrieval_error(retrieval, obs, action, next_obs)
        self.signals.append((env_step, current))
        detection: Detection | None = None
        kind = "change"
        if self.reference is not None:
            detection = self.revert.update(self.retrieval_error(self.reference, obs, action, next_obs), env_step)
            kind = "revert"
        changed = self.change.update(current, env_step)
        if detection is None:
            detection, kind = changed, "change"
        if detection is None:
            return None
        # One change, one detection: both tests start again from the new arm, and the copy of G is
        # the model of the arm before this change (dropped on a revert: the arm is back where G fits).
        settings = self.change.settings
        self.change, self.revert = ChangeDetector(settings, "up"), ChangeDetector(settings, "down")
        self.reference = None if kind == "revert" else self._frozen_copy(retrieval)
        record = {"kind": kind, "signal": current, **detection.to_dict()}
        self.detections.append(record)
        if react_for > 0:
            self.reacting_from = detection.change_step
            self.reacting_until = env_step + react_for
        return record

    @staticmethod
    def _frozen_copy(retrieval: RetrievalNetwork) -> RetrievalNetwork:
        reference = copy.deepcopy(retrieval)
        reference.requires_grad_(False)
        return reference

    def reacting(self, env_steps: int) -> bool:
        return self.reacting_from is not None and env_steps < self.reacting_until

    def sampling_scale(self, config: Any, scale: float, env_steps: int) -> float:
        """The log-flow scale of training actions: scale, divided by adapt_sampling_temperature while
        reacting to a detected change (wider sampling while F's values are stale)."""
        if config.reaction and self.reacting(env_steps):
            return scale / config.adapt_sampling_temperature
        return scale

    def plan(self, config: Any, env_steps: int, buffer_size: int) -> BatchPlan:
        """The sampling and update settings for the updates at env_steps."""
        if not config.reaction or self.reacting_from is None:
            return BatchPlan(0, 0.0, 0.0, False, config.target_update_rate, config.retrieval_updates_per_episode,
                             config.flow_updates_per_episode)
        window = min(max(env_steps - self.reacting_from, 1), buffer_size)
        if not self.reacting(env_steps):
            # After the reaction G stays the model of the arm as it is now: its batches keep their share
            # of transitions since the change (else its error on fresh episodes rises again, a false change).
            return BatchPlan(window, 0.0, config.adapt_retrieval_recent_fraction, False, config.target_update_rate,
                             config.retrieval_updates_per_episode, config.flow_updates_per_episode)
        return BatchPlan(window, config.adapt_recent_fraction, config.adapt_retrieval_recent_fraction,
                         config.adapt_replace_stale_edges, config.adapt_target_rate, config.adapt_retrieval_updates,
                         config.adapt_flow_updates_per_episode)

    # ------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "change": self.change.state_dict(),
            "revert": self.revert.state_dict(),
            "reference": None if self.reference is None else self.reference.state_dict(),
            "detections": [dict(record) for record in self.detections],
            "signals": [list(pair) for pair in self.signals],
            "reacting_from": -1 if self.reacting_from is None else self.reacting_from,
            "reacting_until": self.reacting_until,
        }

    def load_state_dict(self, state: dict[str, Any], retrieval: RetrievalNetwork) -> None:
        """Restore from state_dict(); retrieval is the agent's G (the shape of the frozen copy)."""
        self.change.load_state_dict(state["change"])
        self.revert.load_state_dict(state["revert"])
        if state["reference"] is None:
            self.reference = None
        else:
            self.reference = self._frozen_copy(retrieval)
            self.reference.load_state_dict(state["reference"])
        self.detections = [dict(record) for record in state["detections"]]
        # Checkpoints written before the series was kept have none: it starts at the resume.
        self.signals = [(int(step), float(value)) for step, value in state.get("signals", [])]
        start = int(state["reacting_from"])
        self.reacting_from = None if start < 0 else start
        self.reacting_until = int(state["reacting_until"])
