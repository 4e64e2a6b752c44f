"""Checkpoint files: a fixed header (magic, format version, payload length, SHA-256) then a torch payload.

The header lets a truncated, corrupted or foreign file be refused with a clear CheckpointError
before anything is unpickled; the payload is read with torch.load(weights_only=True), which builds
only tensors and plain containers, so loading a file never runs code from it. numpy arrays are
stored as tensors plus their dtype and come back as numpy arrays.

Files are written atomically: a temp file in the same directory, flushed and fsynced, then
os.replace onto the target (and the directory fsynced), so a crash leaves the old file or the new
one, never a half-written one.

Checkpointable, the agent's base class, owns what a checkpoint of the agent holds and how it is
restored (as stable-baselines3's BaseAlgorithm owns save/load); each part of the agent gives its
own state_dict.
"""
from __future__ import annotations

import hashlib
import io
import random
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import numpy as np
import torch

from winflow_common.atomic_file import atomic_write_bytes
from winflow_ros.flownets.config import WINFlowNetsConfig

if TYPE_CHECKING:
    from winflow_ros.flownets.adaptation import FaultMonitor
    from winflow_ros.flownets.buffer import EpisodeReplayBuffer
    from winflow_ros.flownets.flow_update import FlowUpdate
    from winflow_ros.flownets.phases import PhaseSchedule
    from winflow_ros.flownets.retrieval_update import RetrievalUpdate
    from winflow_ros.flownets.temperature import BetaTuner

MAGIC = b"WINFLOWNETS-CKPT"
FORMAT_VERSION = 1
_HEADER = struct.Struct(f"<{len(MAGIC)}sIQ32s")  # magic, version, payload length, sha256 of the payload
_NDARRAY_TAG = "__ndarray__"


class CheckpointError(ValueError):
    """A file that is not a readable checkpoint of this format (missing, truncated, corrupt, foreign)."""


def _encode(value: Any) -> Any:
    """numpy arrays -> tagged tensors, recursively; numpy scalars -> Python numbers."""
    if isinstance(value, np.ndarray):
        wide = value.astype(np.int64) if value.dtype in (np.uint16, np.uint32) else value
        return {_NDARRAY_TAG: torch.from_numpy(np.ascontiguousarray(wide)), "dtype": value.dtype.str}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {key: _encode(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_encode(item) for item in value)
    return value


def _decode(value: Any) -> Any:
    if isinstance(value, dict):
        if _NDARRAY_TAG in value:
            return np.asarray(value[_NDARRAY_TAG].numpy(), dtype=np.dtype(value["dtype"]))
        return {key: _decode(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_decode(item) for item in value)
    return value


def write_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    """Serialise state (tensors, numpy arrays, plain containers) to path, atomically."""
    target = Path(path)
    buffer = io.BytesIO()
    torch.save(_encode(state), buffer)
    payload = buffer.getbuffer()  # a view: no second copy of a buffer-sized payload
    header = _HEADER.pack(MAGIC, FORMAT_VERSION, len(payload), hashlib.sha256(payload).digest())
    atomic_write_bytes(target, header, payload)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The state written by write_checkpoint; CheckpointError with the reason for any other file."""
    try:
        with open(path, "rb") as stream:
            data = stream.read()
    except OSError as error:
        raise CheckpointError(f"{path}: cannot read checkpoint: {error.strerror or error}") from None
    if len(data) < _HEADER.size or not data.startswith(MAGIC):
        raise CheckpointError(f"{path}: not a WINFlowNets checkpoint (no {MAGIC.decode()} header)")
    _, version, length, digest = _HEADER.unpack_from(data)
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version}, this code reads version {FORMAT_VERSION}")
    payload = memoryview(data)[_HEADER.size:]
    if len(payload) != length:
        raise CheckpointError(f"{path}: truncated or padded checkpoint: {len(payload)} payload bytes, header says {length}")
    if hashlib.sha256(payload).digest() != digest:
        raise CheckpointError(f"{path}: corrupt checkpoint: the payload checksum does not match the header")
    stream = io.BytesIO(payload)
    del payload, data  # the stream holds the only copy from here on
    try:
        state = torch.load(stream, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unpickling failure means the same thing to the caller
        raise CheckpointError(f"{path}: checkpoint payload cannot be read: {error}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: checkpoint payload is a {type(state).__name__}, expected a dict")
    return _decode(state)


class Checkpointable:
    """save/load of a WINFlowNetsAgent: networks, optimisers, buffer(s), phase, counters, RNG state, fault monitor."""

    config: WINFlowNetsConfig
    state_dim: int
    action_dim: int
    flow_update: FlowUpdate
    retrieval_update: RetrievalUpdate
    flow_buffer: EpisodeReplayBuffer
    retrieval_buffer: EpisodeReplayBuffer
    phases: PhaseSchedule
    monitor: FaultMonitor
    beta_tuner: BetaTuner | None
    env_steps: int
    episodes: int
    pretrain_env_steps: int
    _training: bool
    _episode_ended: bool
    _actors_made: int
    _act_rng: torch.Generator
    _eval_rng: torch.Generator
    _replay_rng: np.random.Generator

    def state_dict(self) -> dict[str, Any]:
        """Everything to resume exactly, as plain tensors, arrays, numbers and strings."""
        buffers = {"flow": self.flow_buffer.state_dict()}
        if self.retrieval_buffer is not self.flow_buffer:
            buffers["retrieval"] = self.retrieval_buffer.state_dict()
        flow, retrieval = self.flow_update.state_dict(), self.retrieval_update.state_dict()
        return {
            "config": self.config.to_dict(),
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "flow": flow["flow"],
            "target_flow": flow["target_flow"],
            "average_flow": flow["average_flow"],
            "averaged_updates": flow["averaged_updates"],
            "retrieval": retrieval["retrieval"],
            "flow_optimizer": flow["flow_optimizer"],
            "retrieval_optimizer": retrieval["retrieval_optimizer"],
            "buffers": buffers,
            "phase": self.phases.phase,
            "retrieval_frozen": retrieval["retrieval_frozen"],
            "training": self._training,
            "episode_ended": self._episode_ended,
            "monitor": self.monitor.state_dict(),
            "beta_tuner": None if self.beta_tuner is None else self.beta_tuner.state_dict(),
            "counters": {
                "env_steps": self.env_steps, "episodes": self.episodes, "pretrain_env_steps": self.pretrain_env_steps,
                "flow_updates": self.flow_update.updates, "retrieval_updates": self.retrieval_update.updates,
                "actors_made": self._actors_made,
            },
            "rng": {
                "act": self._act_rng.get_state(),
                "eval": self._eval_rng.get_state(),
                "replay": self._replay_rng.bit_generator.state,
                "torch_global": torch.get_rng_state(),
                "numpy_global": np.random.get_state(),
                "python_global": random.getstate(),
            },
        }

    def save(self, path: str | Path) -> None:
        """Write a checkpoint atomically (temp file in the same directory, fsync, os.replace)."""
        write_checkpoint(path, self.state_dict())

    @classmethod
    def load(cls, path: str | Path) -> Self:
        """The agent saved at path, resuming exactly where it stopped (the process's global RNGs too).

        A missing, truncated, corrupt or foreign file raises CheckpointError and changes nothing.
        """
        state = read_checkpoint(path)
        try:
            agent = cls(WINFlowNetsConfig.from_stored(state["config"]), int(state["state_dim"]), int(state["action_dim"]))
            agent._load_state(state)
            rng = state["rng"]
            global_states = (rng["torch_global"], rng["numpy_global"], rng["python_global"])
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise CheckpointError(f"{path}: checkpoint content does not fit a WINFlowNets agent: {error!r}") from None
        torch.set_rng_state(global_states[0])
        np.random.set_state(global_states[1])
        random.setstate(global_states[2])
        return agent

    def _load_state(self, state: dict[str, Any]) -> None:
        self.phases.load(state["phase"])
        self.flow_update.load_state_dict(state)
        self.retrieval_update.load_state_dict(state)
        self.flow_buffer.load_state_dict(state["buffers"]["flow"])
        if self.retrieval_buffer is not self.flow_buffer:
            self.retrieval_buffer.load_state_dict(state["buffers"]["retrieval"])
        self._training = bool(state["training"])
        self._episode_ended = bool(state["episode_ended"])
        self.monitor.load_state_dict(state["monitor"], self.retrieval_update.retrieval)
        if self.beta_tuner is not None:  # a config with flow_beta_tuning was saved by code that writes its state
            self.beta_tuner.load_state_dict(state["beta_tuner"])
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.episodes = int(counters["episodes"])
        self.pretrain_env_steps = int(counters["pretrain_env_steps"])
        self.flow_update.updates = int(counters["flow_updates"])
        self.retrieval_update.updates = int(counters["retrieval_updates"])
        self._actors_made = int(counters["actors_made"])
        rng = state["rng"]
        self._act_rng.set_state(rng["act"])
        self._eval_rng.set_state(rng["eval"])
        self._replay_rng.bit_generator.state = rng["replay"]
