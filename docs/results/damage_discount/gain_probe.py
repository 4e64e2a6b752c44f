"""Probe: the actuators' authority from a linear fit of the state change on (state, action), after / before the switch."""
import sys
sys.path.insert(0, ".")  # run from the repository root; the cache path is this machine's
import numpy as np
import torch
from winflow_ros.flownets import WINFlowNetsAgent
from winflow_ros.flownets.trainer import run_episode
from winflow_ros.env.gym_env import make_env
from winflow_ros.benchmark.spec import derived_seed
torch.set_num_threads(1)
seed = int(sys.argv[1])
path = f"/work/runs/s34/adapt_cache/normal_s{seed}_50000_discount=0.95.ckpt"

def action_effect(obs, action, next_obs):
    x = np.concatenate([action, obs, np.ones((len(obs), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(x, next_obs - obs, rcond=None)
    return coef[: action.shape[1]]  # (A, S)

def ratio(after, before):
    return float((after * before).sum() / (before * before).sum())

for fault in ("none", "actuator_damage", "reduced_rom"):
    agent = WINFlowNetsAgent.load(path)
    before = action_effect(*agent.flow_buffer.last_transitions(5000))
    env = make_env(fault=fault, seed=derived_seed(seed, agent.env_steps))
    start = agent.env_steps
    out = []
    for mark in (250, 500, 1000, 2000, 4000):
        while agent.env_steps < start + mark:
            run_episode(env, agent)
        after = action_effect(*agent.flow_buffer.last_transitions(agent.env_steps - start))
        qv = ratio(after[:, 6:8], before[:, 6:8])
        out.append(f"{mark}: {ratio(after, before):.3f} (qvel {qv:.3f})")
    print(f"seed {seed} {fault:16s} " + ", ".join(out), f"detections {[(d['env_step'] - start, d['kind'], d.get('reacted')) for d in agent.detections if d['env_step'] > start]}", flush=True)
