"""The loop's records and lines: episode and adaptation records, the phase, progress lines, diagnostics.

training.py makes the records of each trained episode (they need the agent's counters right after
its update); Reporter publishes them through the ports, the episode record last (whoever waits for
it, the main job, has the return and the phase by then), logs a progress line every
log_every_episodes training or act-only episodes, and assembles the node's diagnostics values.
Reporter.report runs on the training thread in realtime mode, on the executor thread otherwise.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from winflow_common.graph import AdaptationRecord, EpisodeRecord
from winflow_ros.control.episodes import Episode
from winflow_ros.control.ports import ControlPorts, OnlineSettings
from winflow_ros.control.sim_link import SimLink
from winflow_ros.flownets import WINFlowNetsAgent

RECENT_RETURNS = 10  # training returns averaged in a progress line
STEP_TIME_WINDOW = 500  # state arrival times kept for a progress line's steps/s


def episode_record(agent: WINFlowNetsAgent, episode: Episode, losses: dict[str, float | None]) -> EpisodeRecord:
    """The learning/episode record of `episode`, with the agent's counters after its update."""
    return EpisodeRecord(
        episode=agent.episodes, env_steps=agent.env_steps, episode_return=episode.episode_return,
        phase=episode.phase, evaluation=episode.evaluation, training=episode.training, losses=losses,
        evaluation_round=episode.evaluation_round, evaluation_index=episode.evaluation_index,
        buffer_size=agent.buffer_size, sim_time=episode.state.stamp * 1e-9,
        pretrain_env_steps=(agent.pretrain_env_steps
                            if agent.phase == "pretrain" or episode.phase == "pretrain" else None))


def adaptation_record(agent: WINFlowNetsAgent, detection: dict[str, Any], sim_time: float | None) -> AdaptationRecord:
    """The learning/adaptation record of a change of the arm the agent's fault monitor detected."""
    return AdaptationRecord(
        kind=detection["kind"], env_step=detection["env_step"], change_step=detection["change_step"],
        signal=detection["signal"], baseline=detection["baseline"], statistic=detection["statistic"],
        reacting_until=(agent.monitor.reacting_until if detection.get("reacted", agent.config.reaction)
                        else detection["env_step"]),
        changed_share=detection.get("changed_share", math.nan), flow_reset=detection.get("flow_reset", "none"),
        authority=detection.get("authority", math.nan), sim_time=sim_time)


@dataclass(frozen=True)
class TrainedEpisode:
    """What a complete episode did to the agent: what Reporter publishes of it."""

    episode: Episode
    record: EpisodeRecord
    losses: dict[str, float | None]
    adaptation: AdaptationRecord | None  # a change of the arm detected by this episode's update
    phase: str  # the agent's phase after the update


class Reporter:
    """Publishes records and the phase, logs progress, and keeps what the diagnostics report of them."""

    def __init__(self, settings: OnlineSettings, ports: ControlPorts) -> None:
        self.settings = settings
        self._ports = ports
        self._reported_episodes = 0  # training and act-only episodes: the progress-line cadence (not evaluations)
        self._recent_returns: deque[float] = deque(maxlen=RECENT_RETURNS)  # of training episodes
        self._last_eval_return: float | None = None
        self._last_losses: dict[str, float | None] = {}
        self._published_phase: str | None = None
        self._step_times: deque[float] = deque(maxlen=STEP_TIME_WINDOW)

    def step(self, received: float) -> None:
        """A control step's state arrived at `received`: for the steps/s of the progress lines."""
        self._step_times.append(received)

    def publish_phase(self, phase: str) -> None:
        if phase != self._published_phase:
            self._published_phase = phase
            self._ports.publish_phase(phase)
            self._ports.log("info", f"phase: {phase}")

    def report(self, outcome: TrainedEpisode) -> None:
        """Publish and log a trained (or evaluation, or act-only) episode."""
        episode, record = outcome.episode, outcome.record
        if episode.evaluation:
            self._last_eval_return = episode.episode_return
        elif episode.training:
            self._last_losses = outcome.losses
            self._recent_returns.append(episode.episode_return)
        if outcome.adaptation is not None:
            self._report_adaptation(outcome.adaptation)
        self.publish_phase(outcome.phase)
        self._ports.publish_episode(record, episode.episode_return if episode.trained else None)
        self._log_progress(record)

    def _report_adaptation(self, record: AdaptationRecord) -> None:
        self._ports.publish_adaptation(record)
        reaction = (f"reacting until env step {record.reacting_until}" if record.reacting_until > record.env_step
                    else "no reaction")
        if record.flow_reset != "none":
            reaction += f", F re-initialised ({'its output layer' if record.flow_reset == 'last' else 'every layer'})"
        changed = (f"; {record.changed_share:.0%} of its transitions changed" if math.isfinite(record.changed_share)
                   else "")
        if math.isfinite(record.authority):
            changed += f"; the actuators move it {record.authority:.0%} as far as before"
        self._ports.log("warning", f"fault monitor: {record.kind} of the arm detected at env step {record.env_step} "
                        f"(began near {record.change_step}; signal {record.signal:.4g}, baseline "
                        f"{record.baseline:.4g}{changed}); {reaction}")

    def _log_progress(self, record: EpisodeRecord) -> None:
        if record.evaluation:  # rare and the figure users look for: always logged
            self._ports.log("info", f"evaluation episode after {record.env_steps} env steps | "
                            f"return {record.episode_return:.2f} (argmax of F, not stored)")
            return
        # Evaluations are not counted here, so a progress line falls on no evaluation's turn.
        self._reported_episodes += 1
        if self._reported_episodes % self.settings.log_every_episodes:
            return
        if not record.training:
            self._ports.log("info", f"act-only episode | return {record.episode_return:.2f} (argmax of F) | training "
                            f"is off: nothing stored or trained, agent at {record.episode} episodes, "
                            f"{record.env_steps} env steps")
            return
        count = len(self._recent_returns)
        losses = " ".join(f"{k} {'n/a' if v is None else f'{v:.4g}'}" for k, v in record.losses.items())
        rate = ""
        if len(self._step_times) > 1:
            span = self._step_times[-1] - self._step_times[0]
            rate = f" | {(len(self._step_times) - 1) / span:.0f} steps/s" if span > 0 else ""
        self._ports.log(
            "info",
            f"episode {record.episode} | env steps {record.env_steps} | phase {record.phase} | "
            f"return {record.episode_return:.2f} (mean of last {count}: {float(np.mean(self._recent_returns)):.2f}) | "
            f"{losses} | buffer {record.buffer_size}{rate}")

    def diagnostics(self, agent: WINFlowNetsAgent, link: SimLink, discarded_episodes: int,
                    training_backlog: int) -> tuple[list[str], dict[str, str]]:
        """(problems, key values) for the node's diagnostics status."""
        # list() copies a deque in one step, safe while another thread appends.
        latencies = np.array(list(link.latencies)) * 1e3
        reset_times = list(link.reset_times)
        problems = []
        if not link.sim_heard:
            problems.append("no state from the sim")
        if link.dropped_states:
            problems.append(f"{link.dropped_states} invalid states dropped (last: {link.last_drop_reason})")
        if agent.config.reaction and agent.monitor.reacting(agent.env_steps):
            problems.append(f"adapting to a change of the arm detected near env step {agent.monitor.reacting_from} "
                            f"(until {agent.monitor.reacting_until})")
        last_detection = agent.detections[-1] if agent.detections else None
        values = {
            "mode": "realtime" if self.settings.realtime else "lockstep",
            "variant": agent.config.variant,
            "phase": agent.phase,
            "training": str(agent.training).lower(),
            "episodes": str(agent.episodes),
            "env_steps": str(agent.env_steps),
            "buffer_size": str(agent.buffer_size),
            "last_return": f"{self._recent_returns[-1]:.4f}" if self._recent_returns else "",
            "last_eval_return": "" if self._last_eval_return is None else f"{self._last_eval_return:.4f}",
            "dropped_states": str(link.dropped_states),
            "last_drop_reason": link.last_drop_reason,
            "discarded_episodes": str(discarded_episodes),
            "detections": str(len(agent.detections)),
            "last_detection": "" if last_detection is None else f"{last_detection['kind']} at {last_detection['env_step']}",
            "resent_commands": str(link.resent_commands),
            "sim_connected": str(link.sim_heard).lower(),
            "training_backlog": str(training_backlog),
            "latency_p50_ms": f"{np.percentile(latencies, 50):.3f}" if latencies.size else "",
            "latency_p99_ms": f"{np.percentile(latencies, 99):.3f}" if latencies.size else "",
            "latency_samples": str(latencies.size),
            "reset_p50_ms": f"{np.percentile(reset_times, 50) * 1e3:.1f}" if reset_times else "",
            **{k: "" if v is None else f"{v:.6g}" for k, v in self._last_losses.items()},
        }
        return problems, values
