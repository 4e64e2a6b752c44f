"""What the online-loop tests share: the graph as the loop's ports see it, a clock the test moves, sim
messages as plain objects shaped like JointState and PointStamped, a tiny learning config, episodes."""
import json
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from winflow_ros.control.episodes import Episode, Transition
from winflow_ros.control.sim_link import STATE_PARTS, State
from winflow_ros.env import task
from winflow_ros.flownets import WINFlowNetsConfig

TINY = WINFlowNetsConfig(warmup_steps=task.EPISODE_STEPS, candidate_actions=32, flow_actions=2, outflow_actions=4,
                         flow_updates_per_episode=2, flow_batch_size=32, retrieval_updates_per_episode=2,
                         retrieval_batch_size=32)
SIM_TIMEOUT = 3.0


@dataclass
class Ports:
    """The graph as the loop sees it, recorded (`events`: the kind of every publish, in order)."""

    service_ready: bool = True
    commands: list = field(default_factory=list)
    resets: int = 0
    reset_seeds: list = field(default_factory=list)
    abandoned: int = 0
    records: list = field(default_factory=list)
    training_returns: list = field(default_factory=list)
    phases: list = field(default_factory=list)
    adaptations: list = field(default_factory=list)
    logs: list = field(default_factory=list)
    events: list = field(default_factory=list)

    def send_command(self, action):
        self.commands.append(np.asarray(action).copy())

    def request_reset(self, seed=None):
        if self.service_ready:
            self.resets += 1
            self.reset_seeds.append(seed)
        return self.service_ready

    def abandon_reset(self):
        self.abandoned += 1

    def publish_episode(self, record, training_return):
        self.records.append(json.loads(record.to_json()))  # what goes on the topic
        self.training_returns.append(training_return)
        self.events.append("episode")

    def publish_phase(self, phase):
        self.phases.append(phase)
        self.events.append("phase")

    def publish_adaptation(self, record):
        self.adaptations.append(json.loads(record.to_json()))
        self.events.append("adaptation")

    def log(self, level, message):
        self.logs.append((level, message))

    def warnings(self, text):
        return [message for level, message in self.logs if level == "warning" and text in message]

    def infos(self, text):
        return [message for level, message in self.logs if level == "info" and text in message]


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def header(stamp):
    return SimpleNamespace(stamp=SimpleNamespace(sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000))


def messages(stamp, rng, joints=("joint0", "joint1")):
    joint_state = SimpleNamespace(header=header(stamp), name=list(joints), position=list(rng.uniform(-1, 1, 2)),
                                  velocity=list(rng.uniform(-1, 1, 2)))
    points = [SimpleNamespace(header=header(stamp), point=SimpleNamespace(x=x, y=y, z=0.01))
              for x, y in rng.uniform(-0.2, 0.2, (2, 2))]
    return dict(zip(STATE_PARTS, (joint_state, *points)))


def random_state(rng, stamp=20_000_000, received=100.0):
    return State(stamp, rng.uniform(-1, 1, task.OBSERVATION_SIZE).astype(np.float32),
                 np.append(rng.uniform(-0.2, 0.2, 2), 0.01), np.append(rng.uniform(-0.2, 0.2, 2), 0.01), received)


def complete_episode(agent, rng, phase=None, generation=0, evaluation=False, training=True):
    """A full episode of random states with the agent's actions, as the loop hands it to the trainer."""
    state = random_state(rng)
    episode = Episode(phase=agent.phase if phase is None else phase, state=state, agent_generation=generation,
                      evaluation=evaluation, training=training,
                      evaluation_round=1 if evaluation else None, evaluation_index=0 if evaluation else None)
    for step in range(task.EPISODE_STEPS):
        action = agent.act(state.obs, episode.evaluation or not episode.training)
        following = random_state(rng, stamp=state.stamp + 20_000_000)
        reward, distance = task.reward(following.fingertip, following.target, action)
        episode.transitions.append(Transition(state.obs, action, reward, following.obs,
                                              step + 1 == task.EPISODE_STEPS, distance))
        episode.episode_return += reward
        episode.action, episode.state, state = action, following, following
    return episode


def wait_for(condition, timeout=60.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)
