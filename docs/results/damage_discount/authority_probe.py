"""Probe: does G measure how much authority the actuators kept? Spread of G's parents over actions, after / before."""
import sys, copy
sys.path.insert(0, "/work/main")
import torch
from winflow_ros.flownets import WINFlowNetsAgent
from winflow_ros.flownets.trainer import run_episode
from winflow_ros.env.gym_env import make_env
from winflow_ros.benchmark.spec import derived_seed
torch.set_num_threads(1)
seed, steps = int(sys.argv[1]), int(sys.argv[2])
path = f"/work/runs/s34/adapt_cache/normal_s{seed}_50000_discount=0.95.ckpt"

def spread(g, states, actions):
    with torch.no_grad():
        parents = g(states.unsqueeze(1), actions)            # (N, K, S)
        return float(parents.std(dim=1).pow(2).sum(-1).sqrt().mean())

for fault in ("none", "actuator_damage", "reduced_rom"):
    agent = WINFlowNetsAgent.load(path)
    before = copy.deepcopy(agent.retrieval).requires_grad_(False)
    env = make_env(fault=fault, seed=derived_seed(seed, agent.env_steps))
    start = agent.env_steps
    while agent.env_steps < start + steps:
        run_episode(env, agent)
    obs, action, next_obs = agent.flow_buffer.last_transitions(min(2000, steps))
    states = torch.from_numpy(next_obs)
    gen = torch.Generator().manual_seed(0)
    actions = torch.rand((states.shape[0], 16, 2), generator=gen) * 2 - 1
    now, then = spread(agent.retrieval, states, actions), spread(before, states, actions)
    ref = agent.monitor.reference
    at_detection = spread(ref, states, actions) if ref is not None else float("nan")
    print(f"seed {seed} {fault:16s} after {steps}: spread now {now:.5f}, at the switch {then:.5f}, ratio {now / then:.3f}; "
          f"frozen copy at the detection {at_detection:.5f} (ratio now/it {now / at_detection:.3f}); detections "
          f"{[(d['env_step'] - start, d['kind']) for d in agent.detections if d['env_step'] > start]}", flush=True)
