"""Checkpoints alone, with a real tiny agent: which saved agent fits, the periodic checkpoint, failed writes."""
import numpy as np
import pytest
import torch

from control_helpers import SIM_TIMEOUT, TINY, Ports, complete_episode
from winflow_ros.control.checkpoints import Checkpoints, agent_summary, fitting_agent
from winflow_ros.control.ports import OnlineSettings
from winflow_ros.env import task
from winflow_ros.flownets import CheckpointError, WINFlowNetsAgent


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def trained_agent(episodes):
    agent = WINFlowNetsAgent(TINY, task.OBSERVATION_SIZE, task.ACTION_SIZE)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        for t in complete_episode(agent, rng).transitions:
            agent.observe(t.obs, t.action, t.reward, t.next_obs, t.episode_end, t.distance)
        agent.end_episode()
    return agent


def make_checkpoints(path, every=0):
    ports = Ports()
    settings = OnlineSettings(realtime=False, sim_timeout=SIM_TIMEOUT, checkpoint_every_episodes=every,
                              checkpoint_path=path)
    return Checkpoints(settings, ports), ports


def test_a_saved_agent_fits_with_the_nodes_runtime_fields_and_training(tmp_path):
    checkpoints, _ = make_checkpoints(tmp_path / "new" / "policy.ckpt")
    agent = trained_agent(1)
    path = checkpoints.save(agent)  # the folder is made
    node_config = TINY.replace(flow_updates_per_episode=5)  # a runtime field: the node's value wins
    loaded = fitting_agent(path, node_config, training=False)
    assert loaded.config is node_config and not loaded.training
    assert agent_summary(loaded) == agent_summary(agent) == f"phase dual, 1 episodes, {task.EPISODE_STEPS} env steps, " \
                                                            f"buffer {task.EPISODE_STEPS}"


def test_a_checkpoint_with_other_fixed_fields_is_refused_naming_them(tmp_path):
    checkpoints, _ = make_checkpoints(tmp_path / "policy.ckpt")
    path = checkpoints.save(trained_agent(0))
    with pytest.raises(CheckpointError, match="flow_hidden: checkpoint 128, node 64"):
        fitting_agent(path, TINY.replace(flow_hidden=64), training=True)


def test_the_periodic_checkpoint_comes_every_n_trained_episodes_only(tmp_path):
    path = tmp_path / "policy.ckpt"
    checkpoints, ports = make_checkpoints(path, every=2)
    one, two = trained_agent(1), trained_agent(2)
    episode = complete_episode(one, np.random.default_rng(1))
    checkpoints.after_update(one, episode)
    assert not path.exists()
    checkpoints.after_update(two, complete_episode(two, np.random.default_rng(1), evaluation=True))
    checkpoints.after_update(two, complete_episode(two, np.random.default_rng(1), training=False))
    assert not path.exists()  # not after an evaluation or an act-only episode
    two.set_training(False)
    checkpoints.after_update(two, episode)
    assert not path.exists()  # nor once training is off
    two.set_training(True)
    checkpoints.after_update(two, episode)
    assert path.is_file() and ports.infos(f"checkpoint {path} | 2 episodes, {2 * task.EPISODE_STEPS} env steps")
    checkpoints.settings.checkpoint_every_episodes = 0  # the node's runtime parameter: off
    path.unlink()
    checkpoints.after_update(two, episode)
    assert not path.exists()


def test_a_failed_periodic_write_is_logged_and_raises_nothing(tmp_path):
    (tmp_path / "a_file").write_text("")
    checkpoints, ports = make_checkpoints(tmp_path / "a_file" / "policy.ckpt", every=1)
    agent = trained_agent(1)
    checkpoints.after_update(agent, complete_episode(agent, np.random.default_rng(1)))
    assert any(level == "error" and message.startswith("periodic checkpoint not written: ")
               for level, message in ports.logs)
    with pytest.raises(OSError):
        checkpoints.save(agent)  # on request the caller gets the error
