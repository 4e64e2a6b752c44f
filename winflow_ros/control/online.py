"""The policy node's online loop without ROS: each new sim state is one control step.

OnlineLoop wires the parts that each do one job:

- sim_link.SimLink: the lockstep protocol (states from messages, resets, silence, command re-sends);
- episodes.EpisodeSchedule: the episode in progress and the evaluation rounds;
- training.EpisodeTrainer: acting, and training inline (lockstep) or in a thread (realtime);
- reporting.Reporter: episode and adaptation records, the phase, progress lines, diagnostics;
- checkpoints.Checkpoints: the periodic checkpoint, save and load.

It talks to the graph only through ports.ControlPorts, which the node implements, so every rule is
tested without DDS (test_online.py, test_control_*.py). Every method runs on the node's one executor
thread; only realtime training runs in its own. Reference: docs/policy.md.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from winflow_ros.control.checkpoints import Checkpoints, agent_summary, fitting_agent
from winflow_ros.control.episodes import Episode, EpisodeSchedule
from winflow_ros.control.ports import ControlPorts, OnlineSettings
from winflow_ros.control.reporting import Reporter
from winflow_ros.control.sim_link import InvalidState, SimLink, State
from winflow_ros.control.training import EpisodeTrainer
from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig


class OnlineLoop:
    """Acts once per new sim state, ends episodes with a reset, trains on complete episodes."""

    def __init__(self, agent: WINFlowNetsAgent, settings: OnlineSettings, ports: ControlPorts,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self._ports = ports
        self._clock = clock
        self._reporter = Reporter(settings, ports)
        self._checkpoints = Checkpoints(settings, ports)
        self._training = EpisodeTrainer(agent, settings.realtime, self._checkpoints.after_update,
                                        self._reporter.report)
        self._link = SimLink(settings, ports, clock, buffer_size=lambda: self.agent.buffer_size)
        self._schedule = EpisodeSchedule(settings)
        self._discarded = 0  # episodes dropped before their end (the trainer counts those of an old agent)
        self._reporter.publish_phase(agent.phase)

    @property
    def agent(self) -> WINFlowNetsAgent:
        return self._training.agent

    @property
    def sim_lost(self) -> bool:
        return self._link.sim_lost

    @property
    def dropped_states(self) -> int:
        return self._link.dropped_states

    @property
    def resent_commands(self) -> int:
        return self._link.resent_commands

    @property
    def discarded_episodes(self) -> int:
        return self._discarded + self._training.stale_episodes

    # ---- from the sim -------------------------------------------------------------------------

    def on_message(self, part: str, msg: Any) -> None:
        """One message of a sim state; a complete new state is one control step."""
        try:
            state = self._link.receive(part, msg)
        except InvalidState:
            if self._schedule.current is not None:
                self._discard_episode("an invalid state")
            return
        if state is None:
            return
        episode = self._schedule.current
        if episode is None:
            self._maybe_start_episode(state)
        elif state.stamp < episode.state.stamp:
            self._ports.log("warning", "sim time went back (sim restarted?)")
            self._discard_episode("a sim restart")
        else:
            self._step(state)

    def on_reset_done(self, success: bool, message: str) -> None:
        """The answer to the reset in flight: its message holds the stamp of the state the reset published."""
        if self._link.reset_done(success, message) and self._schedule.current is None:
            self._maybe_start_episode(self._link.latest)  # the reset's state may have come before its answer

    def watchdog(self) -> None:
        """Notice a silent sim (discard the partial episode, wait) and retry resets that got no answer."""
        now = self._clock()
        silence = self._link.silence(now)
        if silence == "lost":
            self._discard_episode("the sim went silent")
            self._link.forget_sim()
        if silence is not None or self._schedule.current is not None:
            return
        if self._link.reset_due(now):
            self._request_reset()

    # ---- the episode --------------------------------------------------------------------------

    def _maybe_start_episode(self, state: State | None) -> None:
        """Start an episode from the state the last reset published, or ask for a reset first."""
        if not self._link.reset_answered:
            self._request_reset()
            return
        if not self._link.take_reset_state(state):
            return
        phase = self._training.start_episode()
        episode = self._schedule.begin(state, phase, self.agent.training, self._training.generation)
        self._act(episode)
        self._link.record_reset_time()

    def _step(self, state: State) -> None:
        """Close the transition the last command began; act again, or end the episode and train on it."""
        done = self._schedule.step(state)
        self._reporter.step(state.received)
        if not done:
            self._act(self._schedule.current)
            return
        episode = self._schedule.finish()
        self._link.idle()
        if self._training.realtime:
            self._request_reset()
            self._training.submit(episode)
        else:
            self._training.submit(episode)
            self._link.heard_now()
            self._request_reset()

    def _act(self, episode: Episode) -> None:
        episode.action = self._training.act(episode.state.obs, episode.deterministic)
        self._link.send(episode.state, episode.action)

    def _discard_episode(self, reason: str) -> None:
        """Drop the episode in progress (never learned from) and start over from a reset."""
        episode = self._schedule.discard()
        if episode is not None:
            self._discarded += 1
            self._ports.log("warning", f"discarded the episode in progress ({len(episode.transitions)} steps) "
                            f"after {reason}")
        self._link.restart()

    def _request_reset(self) -> None:
        if self._link.reset_pending:
            return
        agent = self.agent
        index, seed = self._schedule.plan(self._training.next_phase, agent.training, agent.config.seed)
        if self._link.request_reset(seed):
            self._schedule.planned(index, seed)

    # ---- from the node: parameters, checkpoints, diagnostics, stop --------------------------

    def apply(self, config: WINFlowNetsConfig | None, training: bool | None) -> None:
        """Hand validated parameter values to the agent (waits for an update in progress)."""
        self._training.apply(config, training)

    def save_checkpoint(self) -> str:
        """Write the checkpoint now; returns what was saved (CheckpointError or OSError if not)."""
        with self._training.lock:
            path = self._checkpoints.save(self.agent)
            return f"saved {path} ({agent_summary(self.agent)})"

    def load_checkpoint(self, config: WINFlowNetsConfig) -> str:
        """Replace the agent by the checkpoint's (networks, optimisers, buffer, phase, counters, RNG).

        Under a new fault this is the paper's transfer protocol. The fixed fields must match
        `config`; the runtime ones and `training` keep the current values. A bad file or a
        mismatch raises CheckpointError and leaves the running agent untouched.
        """
        path = self.settings.checkpoint_path
        # Reading and checking the file needs no lock: the running agent goes on meanwhile.
        loaded = fitting_agent(path, config, self.agent.training)
        summary = self._training.replace_agent(loaded)
        self._discard_episode("loading a checkpoint")
        self._reporter.publish_phase(loaded.phase)
        return f"loaded {path} ({summary})"

    def diagnostics(self) -> tuple[list[str], dict[str, str]]:
        """(problems, key values) for the node's diagnostics status."""
        return self._reporter.diagnostics(self.agent, self._link, self.discarded_episodes, self._training.backlog)

    def stop(self) -> None:
        """Let the realtime training thread finish its current episode and exit."""
        self._training.stop()
