"""Probe: does the greedy action's selection limit the flows under actuator damage?"""
import sys, json, time
sys.path.insert(0, "/work/main/bench"); sys.path.insert(0, "/work/main")
import numpy as np, torch
from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig
from winflow_ros.flownets.acting import select_action
from winflow_ros.flownets.trainer import evaluate, run_episode
from winflow_ros.env.gym_env import make_env
from winflow_ros.benchmark.spec import DEFAULT_EVAL_SEED, derived_seed
torch.set_num_threads(1)
seed = int(sys.argv[1]); train_steps = int(sys.argv[2])
path = f"/work/runs/s34/adapt_cache/normal_s{seed}_50000_discount=0.95.ckpt"
agent = WINFlowNetsAgent.load(path)

class Variant:
    def __init__(self, net, m, refine=0):
        self.net, self.m, self.refine = net, m, refine
        self.gen = torch.Generator().manual_seed(123)
    def act(self, obs, deterministic=True):
        return select_action(self.net(), np.asarray(obs, np.float32), 2, self.m, 1.0, False, True, self.gen, agent.precision, self.refine)

def variants():
    return {"default": agent, "M5000": Variant(lambda: agent.flow, 5000), "refine200": Variant(lambda: agent.flow, 1000, 200),
            "target": Variant(lambda: agent.flow_update.target_flow, 1000), "M200": Variant(lambda: agent.flow, 200)}

def report(label):
    out = {}
    for fault in ("actuator_damage", "none"):
        env = make_env(fault=fault)
        for name, pol in variants().items():
            out[(fault, name)] = evaluate(env, pol, 30, DEFAULT_EVAL_SEED)[0]
    print(label, {f"{f[:6]}/{n}": round(v, 3) for (f, n), v in out.items()}, flush=True)

report(f"seed {seed} at switch")
env = make_env(fault="actuator_damage", seed=derived_seed(seed, agent.env_steps))
switch = agent.env_steps
for chunk in range(train_steps // 5000):
    while agent.env_steps < switch + 5000 * (chunk + 1):
        run_episode(env, agent)
    report(f"seed {seed} after {agent.env_steps - switch} (detections {[d['env_step'] - switch for d in agent.detections if d['env_step'] > switch]})")
