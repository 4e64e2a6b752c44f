"""Checkpoints of the online agent: the periodic one, and which saved agent fits this node.

A checkpoint is the whole agent (WINFlowNetsAgent.save: networks, optimisers, buffers, phase,
counters, RNG state, fault monitor). A loaded one must match the node's fixed fields, so a file from
another setup is refused and the running agent stays. Callers hold the agent lock (training.py).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from winflow_ros.control.episodes import Episode
from winflow_ros.control.ports import ControlPorts, OnlineSettings
from winflow_ros.flownets import RUNTIME_FIELDS, CheckpointError, WINFlowNetsAgent, WINFlowNetsConfig

CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(WINFlowNetsConfig))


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


class Checkpoints:
    """Writes settings.checkpoint_path: on request, and every checkpoint_every_episodes trained episodes."""

    def __init__(self, settings: OnlineSettings, ports: ControlPorts) -> None:
        self.settings = settings
        self._ports = ports

    def save(self, agent: WINFlowNetsAgent) -> Path:
        """Write the checkpoint now (CheckpointError or OSError if it cannot be written)."""
        path = self.settings.checkpoint_path
        path.parent.mkdir(parents=True, exist_ok=True)
        agent.save(path)
        return path

    def after_update(self, agent: WINFlowNetsAgent, episode: Episode) -> None:
        """The periodic checkpoint, when `episode`'s update made it due; a failed write is logged, training goes on."""
        every = self.settings.checkpoint_every_episodes
        if not (every > 0 and agent.training and episode.trained and agent.episodes % every == 0):
            return
        try:
            path = self.save(agent)
        except (CheckpointError, OSError) as error:
            self._ports.log("error", f"periodic checkpoint not written: {error}")
            return
        self._ports.log("info", f"checkpoint {path} | {agent.episodes} episodes, {agent.env_steps} env steps")
