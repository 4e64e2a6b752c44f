"""Training scheduling: at each episode end between two commands (lockstep), or in a thread (realtime).

Realtime acts with an actor copy of F while its own thread trains the agent; after each update the
thread refreshes a staged copy, and the next episode start swaps the two (a reference swap), so an
episode acts with one set of weights throughout. Locks: the agent lock (the agent) before the
actor lock (the swap) when both are held. Reference: docs/policy.md.
"""
from __future__ import annotations

import queue
import threading
from collections.abc import Callable

import numpy as np

from winflow_ros.control.checkpoints import agent_summary
from winflow_ros.control.episodes import Episode
from winflow_ros.control.reporting import TrainedEpisode, adaptation_record, episode_record
from winflow_ros.flownets import FlowActor, WINFlowNetsAgent, WINFlowNetsConfig

STOP_TIMEOUT = 30.0  # s the realtime thread gets to finish its current episode


class EpisodeTrainer:
    """Owns the agent: acts with it (or its realtime actor) and trains it on complete episodes."""

    def __init__(self, agent: WINFlowNetsAgent, realtime: bool,
                 after_update: Callable[[WINFlowNetsAgent, Episode], None],
                 report: Callable[[TrainedEpisode], None]) -> None:
        """after_update runs under the agent lock after each episode's update (the periodic checkpoint);
        report gets what the episode did, outside the lock."""
        self.realtime = realtime
        self._after_update = after_update
        self._report = report
        self.lock = threading.Lock()  # the agent's, against the realtime thread
        self._agent = agent
        self.generation = 0  # +1 per checkpoint load: an episode of an older agent is not trained on
        self.stale_episodes = 0
        # Realtime: control acts with `actor`; the thread refreshes _staged_actor and flags it.
        self._actor_lock = threading.Lock()
        self.actor: FlowActor | None = None
        self._staged_actor: FlowActor | None = None
        self._staged_phase = agent.phase
        self._staged_fresh = False
        if realtime:
            self.actor, self._staged_actor = agent.make_actor(), agent.make_actor()
        self._queue: queue.Queue[Episode | None] = queue.Queue()
        self.thread = threading.Thread(target=self._train_loop, name="winflow_trainer", daemon=True)
        if realtime:
            self.thread.start()

    @property
    def agent(self) -> WINFlowNetsAgent:
        return self._agent

    @property
    def next_phase(self) -> str:
        """The phase the next episode will act in (realtime: the staged actor's)."""
        return self._staged_phase if self.realtime else self._agent.phase

    @property
    def backlog(self) -> int:
        return self._queue.qsize()

    def start_episode(self) -> str:
        """An episode starts: realtime takes the staged actor if an update refreshed it. Returns its phase."""
        phase = self._agent.phase
        if self.realtime:
            with self._actor_lock:
                if self._staged_fresh:
                    self.actor, self._staged_actor = self._staged_actor, self.actor
                    self._staged_fresh = False
                phase = self._staged_phase
        return phase

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        if self.realtime:
            return self.actor.act(obs, deterministic)
        with self.lock:
            return self._agent.act(obs, deterministic)

    def submit(self, episode: Episode) -> None:
        """A complete episode: lockstep trains on it now, realtime queues it for the thread."""
        if self.realtime:
            self._queue.put(episode)
        else:
            self._train(episode)

    def _train_loop(self) -> None:
        while True:
            episode = self._queue.get()
            if episode is None:
                return
            self._train(episode)

    def _train(self, episode: Episode) -> None:
        """Give a complete episode to the agent, run its updates, then report the outcome.

        An evaluation episode never reaches the agent (the paper evaluates apart from training): no
        observe(), no end_episode(), so the buffer, the counters and the networks stay as they were.
        Nor does an act-only one (begun with `training` off), whatever `training` is by now.
        """
        with self.lock:
            agent = self._agent
            if episode.agent_generation != self.generation:
                self.stale_episodes += 1  # collected before a checkpoint load: not the loaded agent's
                return
            detection = None
            if episode.trained:
                for t in episode.transitions:
                    agent.observe(t.obs, t.action, t.reward, t.next_obs, t.episode_end, t.distance)
                losses = agent.end_episode()
                detection = agent.last_detection
            else:
                losses = {"flow_loss": None, "retrieval_loss": None, "retrieval_lr": agent.retrieval_lr}
            record = episode_record(agent, episode, losses)
            if self.realtime and episode.trained:
                with self._actor_lock:
                    self._staged_actor.sync_from(agent)
                    self._staged_phase, self._staged_fresh = agent.phase, True
            phase = agent.phase
            self._after_update(agent, episode)
            adaptation = None if detection is None else adaptation_record(agent, detection, record.sim_time)
        self._report(TrainedEpisode(episode, record, losses, adaptation, phase))

    def apply(self, config: WINFlowNetsConfig | None, training: bool | None) -> None:
        """Hand validated parameter values to the agent (waits for an update in progress)."""
        with self.lock:
            if config is not None:
                self._agent.config = config
            if training is not None:
                self._agent.set_training(training)

    def replace_agent(self, loaded: WINFlowNetsAgent) -> str:
        """Train and act with `loaded` from now on (waits for an update in progress); returns its summary."""
        with self.lock:
            self._agent = loaded
            self.generation += 1
            if self.realtime:
                with self._actor_lock:
                    self.actor, self._staged_actor = loaded.make_actor(), loaded.make_actor()
                    self._staged_phase, self._staged_fresh = loaded.phase, False
            return agent_summary(loaded)

    def stop(self) -> None:
        """Let the realtime thread finish its current episode and exit."""
        if self.thread.is_alive():
            self._queue.put(None)
            self.thread.join(timeout=STOP_TIMEOUT)
