"""Checkpoints: exact resume (bitwise), atomic writes, refusal of truncated, corrupt and foreign files."""
from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from winflow_ros.env.gym_env import make_env
from winflow_ros.flownets import CheckpointError, WINFlowNetsAgent, WINFlowNetsConfig
from winflow_ros.flownets import checkpoint as checkpoint_module
from winflow_ros.flownets.trainer import run_episode

SMALL = WINFlowNetsConfig(
    flow_hidden=16, retrieval_hidden=16, retrieval_layers=2, candidate_actions=64, flow_actions=4,
    flow_batch_episodes=2, flow_updates_per_episode=2, retrieval_batch_size=32, retrieval_updates_per_episode=2,
    buffer_capacity=180, warmup_steps=100, pretrain_steps=100, pretrain_updates=5, seed=4,
)


def train(agent: WINFlowNetsAgent, episodes: range) -> None:
    """Episode i resets the env with seed i, so the env needs no state of its own across a restart."""
    env = make_env()
    for episode in episodes:
        run_episode(env, agent, seed=episode)


def snapshot(agent: WINFlowNetsAgent) -> dict:
    state = agent.state_dict()
    state["rng"].pop("torch_global"), state["rng"].pop("numpy_global"), state["rng"].pop("python_global")
    return state


def assert_equal_states(first, second, where="state"):
    if isinstance(first, torch.Tensor):
        assert torch.equal(first, second), where
    elif isinstance(first, np.ndarray):
        assert np.array_equal(first, second), where
    elif isinstance(first, dict):
        assert first.keys() == second.keys(), where
        for key in first:
            assert_equal_states(first[key], second[key], f"{where}.{key}")
    elif isinstance(first, (list, tuple)):
        assert len(first) == len(second), where
        for index, (a, b) in enumerate(zip(first, second, strict=True)):
            assert_equal_states(a, b, f"{where}[{index}]")
    else:
        assert first == second, where


@pytest.mark.parametrize("changes", [{"variant": "winflownets"}, {"variant": "cflownets"},
                                     {"variant": "winflownets_v2"}, {"flow_beta_tuning": True, "flow_beta_lr": 0.01},
                                     {"flow_layer_norm": True, "flow_weight_projection": True,
                                      "flow_recency": 0.99, "flow_recency_min": 20, "greedy_average_rate": 0.1}])
def test_save_load_continue_equals_training_straight_through(tmp_path, changes):
    """N episodes, save, load into a new agent, M more == N + M straight: every tensor, array and counter.

    The buffer capacity (180) is below the 8 x 50 transitions, so the ring has wrapped by the end.
    """
    config = SMALL.replace(**changes)
    straight = WINFlowNetsAgent(config, 10, 2)
    train(straight, range(8))

    first = WINFlowNetsAgent(config, 10, 2)
    train(first, range(3))
    path = tmp_path / "agent.ckpt"
    first.save(path)
    del first
    resumed = WINFlowNetsAgent.load(path)
    train(resumed, range(3, 8))
    assert resumed.phase == "dual" and resumed.flow_updates > 0
    if config.flow_beta_tuning:
        assert resumed.flow_beta != config.flow_beta
    assert_equal_states(snapshot(resumed), snapshot(straight))


def test_load_restores_mid_episode_state_and_global_rngs(tmp_path):
    agent = WINFlowNetsAgent(SMALL.replace(variant="winflownets_v1"), 10, 2)
    train(agent, range(1))
    obs = np.zeros(10)
    agent.observe(obs, np.zeros(2), -0.2, obs, False, 0.3)   # an episode in progress
    torch.manual_seed(1), np.random.seed(2), random.seed(3)
    agent.save(tmp_path / "a.ckpt")
    expected = (torch.rand(1), np.random.rand(), random.random())
    loaded = WINFlowNetsAgent.load(tmp_path / "a.ckpt")
    assert (torch.rand(1), np.random.rand(), random.random()) == expected
    assert loaded.flow_buffer.open_length == 1 and loaded.env_steps == 51
    loaded.observe(obs, np.zeros(2), -0.2, obs, True, 0.3)
    loaded.end_episode()
    assert loaded.flow_buffer.episodes == 2


def test_write_is_atomic_and_leaves_no_temp_file(tmp_path, monkeypatch):
    agent = WINFlowNetsAgent(SMALL, 10, 2)
    path = tmp_path / "agent.ckpt"
    agent.save(path)
    good = path.read_bytes()
    train(agent, range(1))

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", crash)   # the write fails after the data went to the temp file
    with pytest.raises(OSError, match="disk full"):
        agent.save(path)
    assert path.read_bytes() == good           # the old checkpoint is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.ckpt"]
    monkeypatch.undo()
    agent.save(path)
    assert WINFlowNetsAgent.load(path).env_steps == 50
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.ckpt"]


@pytest.fixture()
def saved(tmp_path) -> Path:
    agent = WINFlowNetsAgent(SMALL, 10, 2)
    train(agent, range(1))
    path = tmp_path / "agent.ckpt"
    agent.save(path)
    return path


def test_truncated_file_is_refused(saved):
    data = saved.read_bytes()
    for size in (len(data) - 1, len(data) // 2, 40, 5, 0):
        saved.write_bytes(data[:size])
        with pytest.raises(CheckpointError, match="truncated|not a WINFlowNets checkpoint"):
            WINFlowNetsAgent.load(saved)


def test_flipped_byte_is_refused(saved):
    data = bytearray(saved.read_bytes())
    data[len(data) // 2] ^= 0xFF
    saved.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum"):
        WINFlowNetsAgent.load(saved)


def test_random_bytes_missing_file_and_other_versions_are_refused(tmp_path, saved):
    noise = tmp_path / "noise.ckpt"
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError, match="not a WINFlowNets checkpoint"):
        WINFlowNetsAgent.load(noise)
    with pytest.raises(CheckpointError, match="cannot read"):
        WINFlowNetsAgent.load(tmp_path / "missing.ckpt")
    data = bytearray(saved.read_bytes())
    data[len(checkpoint_module.MAGIC)] = 99   # format version field
    saved.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="format version 99"):
        WINFlowNetsAgent.load(saved)


def test_another_torch_file_is_refused(tmp_path):
    foreign = tmp_path / "model.pt"
    torch.save({"flow": torch.nn.Linear(3, 1).state_dict()}, foreign)
    with pytest.raises(CheckpointError, match="not a WINFlowNets checkpoint"):
        WINFlowNetsAgent.load(foreign)


def test_valid_container_with_foreign_content_is_refused(tmp_path):
    """A well-formed file of this format whose payload is not an agent (or was made for other shapes)."""
    path = tmp_path / "other.ckpt"
    checkpoint_module.write_checkpoint(path, {"weights": torch.zeros(3)})
    with pytest.raises(CheckpointError, match="does not fit a WINFlowNets agent"):
        WINFlowNetsAgent.load(path)
    state = WINFlowNetsAgent(SMALL, 10, 2).state_dict()
    state["config"]["flow_hidden"] = 32        # networks in the file no longer fit the config
    checkpoint_module.write_checkpoint(path, state)
    with pytest.raises(CheckpointError, match="does not fit"):
        WINFlowNetsAgent.load(path)
    state["config"]["flow_hidden"] = -1
    checkpoint_module.write_checkpoint(path, state)
    with pytest.raises(CheckpointError, match="flow_hidden must be"):
        WINFlowNetsAgent.load(path)


def test_payload_is_read_without_arbitrary_code(tmp_path):
    """A payload holding a pickled object other than tensors and plain containers is refused by weights_only."""
    path = tmp_path / "evil.ckpt"
    checkpoint_module.write_checkpoint(path, {"object": Path("/etc/passwd")})
    with pytest.raises(CheckpointError, match="payload cannot be read"):
        WINFlowNetsAgent.load(path)


def test_a_checkpoint_from_before_a_field_existed_loads_with_the_value_the_code_had_then(tmp_path):
    """Checkpoints written before flow_layer_norm existed hold F without LayerNorm: a missing field takes its former
    default (FORMER_DEFAULTS), not today's, so the networks fit and training resumes where it stopped."""
    agent = WINFlowNetsAgent(SMALL.replace(flow_layer_norm=False), 10, 2)
    train(agent, range(3))
    path = tmp_path / "old.ckpt"
    agent.save(path)
    state = checkpoint_module.read_checkpoint(path)
    del state["config"]["flow_layer_norm"]
    checkpoint_module.write_checkpoint(path, state)
    assert WINFlowNetsConfig().flow_layer_norm  # today's default differs from what the file ran with
    loaded = WINFlowNetsAgent.load(path)
    assert not loaded.config.flow_layer_norm
    assert_equal_states(snapshot(loaded), snapshot(agent))
    with pytest.raises(ValueError, match="mapping"):
        WINFlowNetsConfig.from_stored(["flow_lr"])


def test_a_checkpoint_of_the_per_tensor_adam_loads_into_the_fused_one_and_trains_on(tmp_path):
    """Checkpoints from before Adam was fused hold the same moments; they load into the fused optimiser and the
    agent trains on from them."""
    agent = WINFlowNetsAgent(SMALL, 10, 2)
    for update in (agent.flow_update, agent.retrieval_update):  # as the agent was built before
        network = update.flow if update is agent.flow_update else update.retrieval
        update.optimizer = torch.optim.Adam(network.parameters(), lr=update.optimizer.param_groups[0]["lr"])
    train(agent, range(3))
    path = tmp_path / "per_tensor_adam.ckpt"
    agent.save(path)
    loaded = WINFlowNetsAgent.load(path)
    for optimizer in (loaded.flow_update.optimizer, loaded.retrieval_update.optimizer):
        assert optimizer.param_groups[0]["fused"]
    moments = [(saved["exp_avg"], saved["exp_avg_sq"], float(saved["step"]))
               for saved in agent.flow_update.optimizer.state_dict()["state"].values()]
    restored = [(kept["exp_avg"], kept["exp_avg_sq"], float(kept["step"]))
                for kept in loaded.flow_update.optimizer.state_dict()["state"].values()]
    assert len(moments) == len(restored) > 0
    assert all(torch.equal(a, b) and torch.equal(c, d) and e == f for (a, c, e), (b, d, f) in zip(moments, restored))
    updates = loaded.flow_updates
    train(loaded, range(3, 6))
    assert loaded.flow_updates > updates
    assert all(torch.isfinite(parameter).all() for parameter in loaded.flow.parameters())
