"""The policy node's online loop without ROS: episodes, resets, realtime staging, training, progress.

OnlineLoop turns the sim's state messages (duck-typed, see winflow_ros.env.task) into commands and
training. It talks to the graph only through ControlPorts, which the node implements with its
publishers and its reset client, so every rule here is tested without DDS (test_online.py).
Threads: every method but the realtime training thread's runs on the node's one executor thread.
Lockstep trains at each episode end, between two commands; realtime trains in its own thread and
acts with actor copies that take the new weights at the next episode start. Reference: docs/policy.md.
"""
from __future__ import annotations

import dataclasses
import json
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from winflow_common.graph import FINGERTIP, JOINT_STATES, TARGET, AdaptationRecord, EpisodeRecord
from winflow_ros.env import task
from winflow_ros.flownets import RUNTIME_FIELDS, CheckpointError, FlowActor, WINFlowNetsAgent, WINFlowNetsConfig

STATE_PARTS = (JOINT_STATES.name, TARGET.name, FINGERTIP.name)  # the messages of one state, by topic
CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(WINFlowNetsConfig))
LATENCY_WINDOW = 2000  # control latencies kept for the diagnostics percentiles
MAX_PENDING_STAMPS = 16  # incomplete states kept while their other parts are on the way
# A re-published state (same stamp) after this long means the sim did not get our command (lost,
# or the sim was paused): send it again. The sim re-publishes only after republish_period (0.5 s)
# without publishing, so a command merely on its way is never doubled.
RESEND_AFTER = 0.25  # s (wall)
LOST_LOG_PERIOD = 10.0  # s (wall) between two "still waiting for the sim" lines
WARNING_PERIOD = 5.0  # s (wall) between two repeats of a warning that can come at every step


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


@dataclass(frozen=True)
class State:
    """One control step's state: observation, the points the reward needs, when it was complete."""

    stamp: int
    obs: np.ndarray
    fingertip: np.ndarray
    target: np.ndarray
    received: float  # clock() when its last part arrived


@dataclass(frozen=True)
class Transition:
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    episode_end: bool
    distance: float


@dataclass
class Episode:
    """An episode in progress; its transitions reach the agent only once it is complete."""

    phase: str
    state: State
    agent_generation: int  # which agent collected it: a checkpoint load starts a new generation
    evaluation: bool = False  # deterministic actions, never stored or trained on
    training: bool = True  # `training` at the episode's start; False: act-only (argmax, never stored)
    evaluation_round: int | None = None  # an evaluation episode's round and index in it (its target's seed)
    evaluation_index: int | None = None
    action: np.ndarray | None = None
    transitions: list[Transition] = field(default_factory=list)
    episode_return: float = 0.0


def stamp_ns(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def fitting_agent(path: Path, config: WINFlowNetsConfig, training: bool) -> WINFlowNetsAgent:
    """The agent saved at path, with `config`'s runtime fields and `training` (CheckpointError if it
    cannot be read or its fixed fields differ from config's)."""
    loaded = WINFlowNetsAgent.load(path)
    mismatched = [f"{name}: checkpoint {getattr(loaded.config, name)!r}, node {getattr(config, name)!r}"
                  for name in CONFIG_FIELDS
                  if name not in RUNTIME_FIELDS and getattr(loaded.config, name) != getattr(config, name)]
    if mismatched:
        raise CheckpointError(f"{path} does not fit this node's fixed parameters: " + "; ".join(mismatched))
    loaded.config = config
    loaded.set_training(training)
    return loaded


def agent_summary(agent: WINFlowNetsAgent) -> str:
    return (f"phase {agent.phase}, {agent.episodes} episodes, {agent.env_steps} env steps, "
            f"buffer {agent.buffer_size}")


class OnlineLoop:
    """Acts once per new sim state, ends episodes with a reset, trains on complete episodes."""

    def __init__(self, agent: WINFlowNetsAgent, settings: OnlineSettings, ports: ControlPorts,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self._ports = ports
        self._clock = clock
        # Locks, against the realtime training thread only: _agent_lock (the agent) before
        # _actor_lock (realtime actor swap) when both are held.
        self._agent_lock = threading.Lock()
        self._agent = agent
        self._agent_generation = 0
        # Realtime: control acts with _actor; the trainer refreshes _staged_actor and flags it, and
        # the next episode start swaps the two (under _actor_lock, a reference swap).
        self._actor_lock = threading.Lock()
        self._actor: FlowActor | None = None
        self._staged_actor: FlowActor | None = None
        self._staged_phase = agent.phase
        self._staged_fresh = False
        if settings.realtime:
            self._actor, self._staged_actor = agent.make_actor(), agent.make_actor()

        # Episode state machine (executor thread only).
        self._parts: dict[int, dict[str, Any]] = {}
        self._last_stamp: int | None = None
        self._latest: State | None = None  # the last valid complete state
        self._last_heard: float | None = None
        self.sim_lost = False
        self._lost_logged_at = -math.inf
        self._warned_at: dict[str, float] = {}
        self._episode: Episode | None = None
        self._reset_pending = False
        self._reset_requested_at = 0.0
        self._reset_stamp: int | None = None  # stamp of the state the last completed reset published
        self._waiting_since = clock()

        # Counters for diagnostics and logs.
        self.dropped_states = 0
        self._last_drop_reason = ""
        self.discarded_episodes = 0
        self.resent_commands = 0
        self._last_command_at = -math.inf
        self._reported_episodes = 0  # training and act-only episodes: the progress-line cadence (not evaluations)
        # Evaluation rounds: after every eval_every_episodes dual training episodes, eval_episodes greedy
        # episodes whose resets reseed the sim with eval_seed + i (fixed targets, the benchmark's first ones).
        self._dual_trained_since_round = 0
        self._evaluation_round = 0
        self._evaluation_left = 0  # episodes of the current round still to finish
        self._planned_evaluation: int | None = None  # index of the evaluation the pending/last reset is for
        self._reseed_training = False  # a round ended: reseed the training stream with the next reset
        self._recent_returns: deque[float] = deque(maxlen=10)  # of training episodes
        self._last_eval_return: float | None = None
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._reset_times: deque[float] = deque(maxlen=100)  # reset request -> first command of the episode
        self._last_losses: dict[str, float | None] = {}
        self._published_phase: str | None = None
        self._step_times: deque[float] = deque(maxlen=500)

        self._training_queue: queue.Queue[Episode | None] = queue.Queue()
        self._trainer = threading.Thread(target=self._train_loop, name="winflow_trainer", daemon=True)
        if settings.realtime:
            self._trainer.start()
        self._publish_phase(agent.phase)

    @property
    def agent(self) -> WINFlowNetsAgent:
        return self._agent

    @property
    def sim_heard(self) -> bool:
        return self._last_heard is not None and not self.sim_lost

    # ---- states and the episode state machine -----------------------------------------------

    def on_message(self, part: str, msg: Any) -> None:
        """Collect the three messages of one stamp; a complete new stamp is one control step."""
        now = self._clock()
        stamp = stamp_ns(msg)
        self._last_heard = now
        if self.sim_lost:
            self.sim_lost = False
            self._ports.log("info", f"sim is back (buffer kept: {self._agent.buffer_size} transitions)"
                            if self._last_stamp is not None else "sim found")
        if stamp == self._last_stamp:
            self._on_republished(stamp, now)
            return
        parts = self._parts.setdefault(stamp, {})
        parts[part] = msg
        if len(parts) < len(STATE_PARTS):
            while len(self._parts) > MAX_PENDING_STAMPS:
                del self._parts[min(self._parts)]
            return
        self._parts = {s: p for s, p in self._parts.items() if s > stamp}
        self._last_stamp = stamp
        self._on_state(stamp, parts, now)

    def _on_republished(self, stamp: int, now: float) -> None:
        """The sim's heartbeat re-published a state already handled: re-send its command if it got lost."""
        episode = self._episode
        if episode is None or episode.state.stamp != stamp or episode.action is None:
            return
        if now - self._last_command_at < RESEND_AFTER:
            return
        self.resent_commands += 1
        self._warn_throttled("resend", f"the sim re-published a state it has our command for; sending it again "
                             f"({self.resent_commands} so far)")
        self._send(episode.action)

    def _warn_throttled(self, kind: str, message: str) -> None:
        """A warning of a kind that may come at every control step: at most one per WARNING_PERIOD."""
        now = self._clock()
        if now - self._warned_at.get(kind, -math.inf) >= WARNING_PERIOD:
            self._warned_at[kind] = now
            self._ports.log("warning", message)

    def _send(self, action: np.ndarray) -> None:
        self._ports.send_command(action)
        self._last_command_at = self._clock()

    def _on_state(self, stamp: int, parts: dict[str, Any], received: float) -> None:
        try:
            obs = task.observation_from_messages(parts["joint_states"], parts["target"], parts["fingertip"])
        except ValueError as error:
            self.dropped_states += 1
            self._last_drop_reason = str(error)
            self._warn_throttled("invalid", f"dropped invalid state ({error}); {self.dropped_states} dropped so far")
            if self._episode is not None:
                self._discard_episode("an invalid state")
            return
        state = State(stamp, obs, _point(parts["fingertip"]), _point(parts["target"]), received)
        self._latest = state
        episode = self._episode
        if episode is None:
            self._maybe_start_episode(state)
        elif stamp < episode.state.stamp:
            self._ports.log("warning", "sim time went back (sim restarted?)")
            self._discard_episode("a sim restart")
        else:
            self._step(episode, state)

    def _step(self, episode: Episode, state: State) -> None:
        """Close the transition the last command began; act again or end the episode."""
        reward, distance = task.reward(state.fingertip, state.target, episode.action)
        done = len(episode.transitions) + 1 >= task.EPISODE_STEPS
        episode.transitions.append(Transition(episode.state.obs, episode.action, reward, state.obs, done, distance))
        episode.episode_return += reward
        episode.state = state
        self._step_times.append(state.received)
        if not done:
            self._act(episode)
            return
        self._episode = None
        self._waiting_since = self._clock()
        if episode.evaluation:
            self._evaluation_left = max(0, self._evaluation_left - 1)
            self._reseed_training = self._evaluation_left == 0
        elif episode.phase == "dual" and episode.training:
            self._dual_trained_since_round += 1
        if self.settings.realtime:
            self._request_reset()
            self._training_queue.put(episode)
        else:
            self._train_and_report(episode)
            self._waiting_since = self._last_heard = self._clock()  # training is not the sim being silent
            self._request_reset()

    def _maybe_start_episode(self, state: State | None) -> None:
        """Start an episode from the state the last reset published, or ask for a reset first."""
        if self._reset_stamp is None:
            self._request_reset()
            return
        if state is None or state.stamp < self._reset_stamp:
            return
        self._reset_stamp = None
        phase = self._agent.phase
        if self.settings.realtime:
            with self._actor_lock:
                if self._staged_fresh:
                    self._actor, self._staged_actor = self._staged_actor, self._actor
                    self._staged_fresh = False
                phase = self._staged_phase
        training = self._agent.training
        index = self._planned_evaluation if training else None
        self._episode = Episode(phase=phase, state=state, agent_generation=self._agent_generation,
                                evaluation=index is not None, training=training,
                                evaluation_round=None if index is None else self._evaluation_round,
                                evaluation_index=index)
        self._act(self._episode)
        self._reset_times.append(self._last_command_at - self._reset_requested_at)

    def _act(self, episode: Episode) -> None:
        deterministic = episode.evaluation or not episode.training
        if self.settings.realtime:
            action = self._actor.act(episode.state.obs, deterministic)
        else:
            with self._agent_lock:
                action = self._agent.act(episode.state.obs, deterministic)
        episode.action = action
        self._send(action)
        self._latencies.append(self._last_command_at - episode.state.received)

    def _discard_episode(self, reason: str) -> None:
        """Drop the episode in progress (never learned from) and start over from a reset."""
        if self._episode is not None:
            self.discarded_episodes += 1
            self._ports.log("warning", f"discarded the episode in progress ({len(self._episode.transitions)} steps) "
                            f"after {reason}")
        self._episode = None
        self._reset_stamp = None
        self._waiting_since = self._clock()

    def _request_reset(self) -> None:
        if self._reset_pending:
            return
        index, seed = self._plan_next_episode()
        if self._ports.request_reset(seed):
            self._reset_pending = True
            self._reset_requested_at = self._clock()
            self._planned_evaluation = index
            if index is None and seed is not None:
                self._reseed_training = False

    def _plan_next_episode(self) -> tuple[int | None, int | None]:
        """(evaluation index or None, sim seed for the reset or None) of the episode the next reset starts.

        Warm-up and pretrain act uniformly by design: only a dual-phase policy is worth evaluating. A
        round's episodes reset with eval_seed + i; the first training episode after a round reseeds the
        training stream (from the agent's seed and the round), so training targets do not repeat the
        evaluation targets' stream.
        """
        settings, agent = self.settings, self._agent
        phase = self._staged_phase if settings.realtime else agent.phase
        if (self._evaluation_left == 0 and settings.eval_every_episodes > 0 and settings.eval_episodes > 0
                and phase == "dual" and agent.training
                and self._dual_trained_since_round >= settings.eval_every_episodes):
            self._evaluation_left, self._dual_trained_since_round = settings.eval_episodes, 0
            self._evaluation_round += 1
        if self._evaluation_left > 0 and agent.training:
            index = settings.eval_episodes - self._evaluation_left
            return index, settings.eval_seed + index
        if self._reseed_training:
            sequence = np.random.SeedSequence([agent.config.seed, self._evaluation_round])
            return None, int(sequence.generate_state(1)[0] >> 1)
        return None, None

    def on_reset_done(self, success: bool, message: str) -> None:
        """The answer to the reset in flight: its message holds the stamp of the state the reset published."""
        self._reset_pending = False
        if not success:
            self._ports.log("warning", f"reset refused: {message}")
            return
        try:
            stamp = json.loads(message)["stamp"]
            self._reset_stamp = int(stamp["sec"]) * 1_000_000_000 + int(stamp["nanosec"])
        except (ValueError, KeyError, TypeError) as error:
            self._ports.log("error", f"reset answer without a state stamp ({error!r}): {message!r}")
            return
        if self._episode is None:
            # The reset's state may have arrived before its answer.
            self._maybe_start_episode(self._latest)

    def watchdog(self) -> None:
        """Notice a silent sim (discard the partial episode, wait) and retry resets that got no answer."""
        now = self._clock()
        silent = now - (self._last_heard if self._last_heard is not None else self._waiting_since)
        if silent > self.settings.sim_timeout:
            if not self.sim_lost:
                self.sim_lost = True
                self._ports.log("warning", f"no state from the sim for {silent:.1f} s; waiting for it "
                                f"(buffer kept: {self._agent.buffer_size} transitions)")
                self._discard_episode("the sim went silent")
                self._abandon_reset()
                self._parts.clear()
            elif now - self._lost_logged_at >= LOST_LOG_PERIOD:
                self._ports.log("warning", f"still waiting for the sim ({silent:.0f} s)")
            else:
                return
            self._lost_logged_at = now
            return
        if self._episode is not None:
            return
        if self._reset_pending and now - self._reset_requested_at > self.settings.sim_timeout:
            self._ports.log("warning", "reset got no answer in time; asking again")
            self._abandon_reset()
        if now - self._waiting_since > self.settings.sim_timeout and self._reset_stamp is not None:
            self._reset_stamp = None  # its state never came (the sim restarted); reset again
        if not self._reset_pending and self._reset_stamp is None:
            self._request_reset()

    def _abandon_reset(self) -> None:
        if self._reset_pending:
            self._ports.abandon_reset()
            self._reset_pending = False
        self._reset_stamp = None
        self._waiting_since = self._clock()

    # ---- training and reporting -------------------------------------------------------------

    def _train_loop(self) -> None:
        """Realtime mode: train on finished episodes as they come, off the control path."""
        while True:
            episode = self._training_queue.get()
            if episode is None:
                return
            self._train_and_report(episode)

    def _train_and_report(self, episode: Episode) -> None:
        """Give a complete episode to the agent, run its updates, publish and log the outcome.

        An evaluation episode never reaches the agent (the paper evaluates apart from training): no
        observe(), no end_episode(), so the buffer, the counters and the networks stay as they were.
        Nor does an act-only one (begun with `training` off), whatever `training` is by now.
        """
        with self._agent_lock:
            agent = self._agent
            if episode.agent_generation != self._agent_generation:
                self.discarded_episodes += 1  # collected before a checkpoint load: not the loaded agent's
                return
            detection = None
            if episode.evaluation or not episode.training:
                losses = {"flow_loss": None, "retrieval_loss": None, "retrieval_lr": agent.retrieval_lr}
            else:
                for t in episode.transitions:
                    agent.observe(t.obs, t.action, t.reward, t.next_obs, t.episode_end, t.distance)
                losses = agent.end_episode()
                detection = agent.last_detection
            record = EpisodeRecord(
                episode=agent.episodes, env_steps=agent.env_steps, episode_return=episode.episode_return,
                phase=episode.phase, evaluation=episode.evaluation, training=episode.training, losses=losses,
                evaluation_round=episode.evaluation_round, evaluation_index=episode.evaluation_index,
                buffer_size=agent.buffer_size, sim_time=episode.state.stamp * 1e-9,
                pretrain_env_steps=(agent.pretrain_env_steps
                                    if agent.phase == "pretrain" or episode.phase == "pretrain" else None))
            if self.settings.realtime and not episode.evaluation and episode.training:
                with self._actor_lock:
                    self._staged_actor.sync_from(agent)
                    self._staged_phase, self._staged_fresh = agent.phase, True
            phase = agent.phase
            every = self.settings.checkpoint_every_episodes
            if (every > 0 and agent.training and episode.training and not episode.evaluation
                    and agent.episodes % every == 0):
                self._periodic_checkpoint(agent)
        trained = not episode.evaluation and episode.training
        if episode.evaluation:
            self._last_eval_return = episode.episode_return
        elif episode.training:
            self._last_losses = losses
            self._recent_returns.append(episode.episode_return)
        if detection is not None:
            self._report_detection(detection, record.sim_time)
        # The episode record last: whoever waits for it (the main job) has the return and the phase by then.
        self._publish_phase(phase)
        self._ports.publish_episode(record, episode.episode_return if trained else None)
        self._log_progress(record)

    def _report_detection(self, detection: dict[str, Any], sim_time: float | None) -> None:
        """Publish and log a change of the arm the agent's fault monitor detected."""
        record = AdaptationRecord(
            kind=detection["kind"], env_step=detection["env_step"], change_step=detection["change_step"],
            signal=detection["signal"], baseline=detection["baseline"], statistic=detection["statistic"],
            reacting_until=self._agent.monitor.reacting_until if self._agent.config.reaction else detection["env_step"],
            sim_time=sim_time)
        self._ports.publish_adaptation(record)
        reaction = (f"reacting until env step {record.reacting_until}" if record.reacting_until > record.env_step
                    else "reaction off")
        self._ports.log("warning", f"fault monitor: {record.kind} of the arm detected at env step {record.env_step} "
                        f"(began near {record.change_step}; G error {record.signal:.4g}, baseline "
                        f"{record.baseline:.4g}); {reaction}")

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

    def _publish_phase(self, phase: str) -> None:
        if phase != self._published_phase:
            self._published_phase = phase
            self._ports.publish_phase(phase)
            self._ports.log("info", f"phase: {phase}")

    # ---- the agent: parameters and checkpoints ----------------------------------------------

    def apply(self, config: WINFlowNetsConfig | None, training: bool | None) -> None:
        """Hand validated parameter values to the agent (waits for an update in progress)."""
        with self._agent_lock:
            if config is not None:
                self._agent.config = config
            if training is not None:
                self._agent.set_training(training)

    def _periodic_checkpoint(self, agent: WINFlowNetsAgent) -> None:
        """Write the periodic checkpoint and log it; a failed write is logged, training goes on."""
        try:
            path = self._save(agent)
        except (CheckpointError, OSError) as error:
            self._ports.log("error", f"periodic checkpoint not written: {error}")
            return
        self._ports.log("info", f"checkpoint {path} | {agent.episodes} episodes, {agent.env_steps} env steps")

    def _save(self, agent: WINFlowNetsAgent) -> Path:
        path = self.settings.checkpoint_path
        path.parent.mkdir(parents=True, exist_ok=True)
        agent.save(path)
        return path

    def save_checkpoint(self) -> str:
        """Write the checkpoint now; returns what was saved (CheckpointError or OSError if not)."""
        with self._agent_lock:
            path = self._save(self._agent)
            return f"saved {path} ({agent_summary(self._agent)})"

    def load_checkpoint(self, config: WINFlowNetsConfig) -> str:
        """Replace the agent by the checkpoint's (networks, optimisers, buffer, phase, counters, RNG).

        Under a new fault this is the paper's transfer protocol. The fixed fields must match
        `config`; the runtime ones and `training` keep the current values. A bad file or a
        mismatch raises CheckpointError and leaves the running agent untouched.
        """
        path = self.settings.checkpoint_path
        # Reading and checking the file needs no lock: the running agent goes on meanwhile.
        loaded = fitting_agent(path, config, self._agent.training)
        with self._agent_lock:
            self._agent = loaded
            self._agent_generation += 1
            if self.settings.realtime:
                with self._actor_lock:
                    self._actor, self._staged_actor = loaded.make_actor(), loaded.make_actor()
                    self._staged_phase, self._staged_fresh = loaded.phase, False
            summary = agent_summary(loaded)
        self._discard_episode("loading a checkpoint")
        self._publish_phase(loaded.phase)
        return f"loaded {path} ({summary})"

    # ---- diagnostics and stop ---------------------------------------------------------------

    def diagnostics(self) -> tuple[list[str], dict[str, str]]:
        """(problems, key values) for the node's diagnostics status."""
        # list() copies a deque in one step; the training thread appends to these while this runs.
        latencies = np.array(list(self._latencies)) * 1e3
        reset_times = list(self._reset_times)
        problems = []
        if not self.sim_heard:
            problems.append("no state from the sim")
        if self.dropped_states:
            problems.append(f"{self.dropped_states} invalid states dropped (last: {self._last_drop_reason})")
        agent = self._agent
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
            "dropped_states": str(self.dropped_states),
            "last_drop_reason": self._last_drop_reason,
            "discarded_episodes": str(self.discarded_episodes),
            "detections": str(len(agent.detections)),
            "last_detection": "" if last_detection is None else f"{last_detection['kind']} at {last_detection['env_step']}",
            "resent_commands": str(self.resent_commands),
            "sim_connected": str(self.sim_heard).lower(),
            "training_backlog": str(self._training_queue.qsize()),
            "latency_p50_ms": f"{np.percentile(latencies, 50):.3f}" if latencies.size else "",
            "latency_p99_ms": f"{np.percentile(latencies, 99):.3f}" if latencies.size else "",
            "latency_samples": str(latencies.size),
            "reset_p50_ms": f"{np.percentile(reset_times, 50) * 1e3:.1f}" if reset_times else "",
            **{k: "" if v is None else f"{v:.6g}" for k, v in self._last_losses.items()},
        }
        return problems, values

    def stop(self) -> None:
        """Let the realtime training thread finish its current episode and exit."""
        if self._trainer.is_alive():
            self._training_queue.put(None)
            self._trainer.join(timeout=30.0)


def _point(msg: Any) -> np.ndarray:
    return np.array([msg.point.x, msg.point.y, msg.point.z])
