"""The policy node through ROS beside the offline trainer, on the same config, in one run.

Run from the repository root (about 3 minutes on 2 cores):
  .venv/bin/python bench/bench_ros_policy.py [--steps 1500] [--warmup-steps 500] [--acting-steps 2500] [--realtime-seconds 40]

lockstep: env steps per second of the policy node driving the sim node over DDS (separate
processes, config/sim.yaml + config/policy.yaml, every update included), per phase, beside
winflow_ros.flownets.trainer.run_episode on ReacherFaultEnv in this process with the same learning
config; then both acting only (training off, dual phase), which isolates the ROS transport cost.
Rates come from per-episode wall times (the `wall_time` of learning/episode; perf_counter offline),
from the end of the first episode of a phase to the end of its last, so start-up is not counted.

realtime: the sim steps at 50 Hz on its own; the policy (mode realtime) trains in its thread while
it controls. Control latency (state received -> command published, measured in the node over its
last 2000 commands, from its diagnostics) p50 and p99 once dual training runs, the control rate
achieved (and the sim's own tick rate, from sim time), the reset gap and the training backlog.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from winflow_ros.env.gym_env import make_env  # noqa: E402
from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig  # noqa: E402
from winflow_ros.flownets.trainer import run_episode  # noqa: E402
from winflow_ros.main_job.children import Child, node_command, run_environment  # noqa: E402
from winflow_ros.nodes.policy_node import CONFIG_FIELDS  # noqa: E402

CONFIG = REPO / "config"
EPISODE_STEPS = 50


def learning_config(**changes) -> WINFlowNetsConfig:
    """The learning fields of config/policy.yaml (what the node runs with), with changes."""
    parameters = yaml.safe_load((CONFIG / "policy.yaml").read_text())["winflow_policy"]["ros__parameters"]
    return WINFlowNetsConfig.from_dict({name: parameters[name] for name in CONFIG_FIELDS}).replace(**changes)


def rates(episodes: list[tuple[str, float]]) -> dict[str, float]:
    """Env steps/s per phase and over the whole run ("all") from (phase, end time) of 50-step episodes."""
    groups = {phase: [t for p, t in episodes if p == phase] for phase in dict.fromkeys(p for p, _ in episodes)}
    groups["all"] = [t for _, t in episodes]
    return {name: (len(times) - 1) * EPISODE_STEPS / (times[-1] - times[0])
            for name, times in groups.items() if len(times) >= 2}


def offline(config: WINFlowNetsConfig, steps: int, training: bool) -> dict[str, float]:
    env = make_env(seed=config.seed)
    agent = WINFlowNetsAgent(config, 10, 2)
    agent.set_training(training)
    episodes = []
    for _ in range(steps // EPISODE_STEPS):
        result = run_episode(env, agent, training=training)
        episodes.append((result.phase, time.perf_counter()))
    return rates(episodes)


class Probe:
    """This benchmark's node: learning/episode records and the policy's diagnostics."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import String

        self.rclpy = rclpy
        self.node = rclpy.create_node("bench_ros_policy")
        self.episodes: list[dict] = []
        self.status: dict[str, str] = {}
        self.node.create_subscription(String, "learning/episode", lambda m: self.episodes.append(json.loads(m.data)),
                                      100)
        self.node.create_subscription(DiagnosticArray, "diagnostics", self._on_diagnostics, 10)

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith("winflow_policy"):
                self.status = {kv.key: kv.value for kv in status.values}

    def spin_until(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out waiting for {what}")
            self.rclpy.spin_once(self.node, timeout_sec=0.1)


def ros_run(probe: Probe, env: dict[str, str], logs: Path, mode: str, policy: dict[str, object],
            until, timeout: float) -> None:
    """Sim + policy processes (mode lockstep/realtime) until until() holds; both stopped after."""
    probe.episodes.clear()
    probe.status = {}
    children = [
        Child("sim", node_command("sim_bridge.sim_node", CONFIG / "sim.yaml", {"mode": mode}),
              logs / f"sim_{mode}.log"),
        # No greedy evaluation episodes: every measured episode is one the offline trainer also runs.
        # A new agent every time, whatever checkpoint the default checkpoint_dir holds.
        Child("policy", node_command("winflow_ros.nodes.policy_node", CONFIG / "policy.yaml",
                                     {"mode": mode, "eval_every_episodes": 0, "resume": False, **policy}),
              logs / f"policy_{mode}.log"),
    ]
    for child in children:
        child.start(env)
    try:
        probe.spin_until(lambda: until() or not all(c.alive() for c in children), timeout, "the ROS run")
        if not all(c.alive() for c in children):
            raise RuntimeError("a node exited:\n" + "\n".join(c.log_tail() for c in children))
    finally:
        for child in reversed(children):
            child.stop()


def ros_lockstep(probe: Probe, env: dict[str, str], logs: Path, steps: int,
                 policy: dict[str, object]) -> dict[str, float]:
    ros_run(probe, env, logs, "lockstep", policy, lambda: len(probe.episodes) >= steps // EPISODE_STEPS, 900)
    return rates([(e["phase"], e["wall_time"]) for e in probe.episodes])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1500, help="env steps of each lockstep measurement")
    parser.add_argument("--warmup-steps", type=int, default=500)
    parser.add_argument("--acting-steps", type=int, default=2500, help="env steps of the acting-only measurements")
    parser.add_argument("--realtime-seconds", type=float, default=40.0, help="dual-phase realtime control time")
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = run_environment(int(os.environ.get("ROS_DOMAIN_ID", 201 + os.getpid() % 30)))
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    logs = Path("/tmp") / f"bench_ros_policy_{os.getpid()}"
    logs.mkdir(parents=True, exist_ok=True)
    config = learning_config(warmup_steps=args.warmup_steps)
    print(f"config/policy.yaml learning config, warm-up {args.warmup_steps}: M={config.candidate_actions} "
          f"K={config.flow_actions} B={config.flow_batch_episodes}x{config.flow_updates_per_episode} "
          f"G updates {config.retrieval_updates_per_episode}/episode, F {config.flow_layers}x{config.flow_hidden}, "
          f"G {config.retrieval_layers}x{config.retrieval_hidden}; 1 torch thread; "
          f"ROS_DOMAIN_ID {env['ROS_DOMAIN_ID']}")

    import rclpy

    rclpy.init()
    probe = Probe()
    try:
        offline_training = offline(config, args.steps, training=True)
        ros_training = ros_lockstep(probe, env, logs, args.steps, {"warmup_steps": args.warmup_steps})
        acting = learning_config(warmup_steps=0)
        offline_acting = offline(acting, args.acting_steps, training=False)
        ros_acting = ros_lockstep(probe, env, logs, args.acting_steps, {"warmup_steps": 0, "training": False})
        print("\nlockstep env steps/s (wall, every update included)")
        print(f"{'measurement':34s} {'offline':>9s} {'ROS':>9s} {'ROS/offline':>12s}")
        for label, off, ros in (("training, warm-up", offline_training["warmup"], ros_training["warmup"]),
                                ("training, dual", offline_training["dual"], ros_training["dual"]),
                                ("training, whole run", offline_training["all"], ros_training["all"]),
                                ("acting only (dual, no updates)", offline_acting["dual"], ros_acting["dual"])):
            print(f"{label:34s} {off:9.1f} {ros:9.1f} {ros / off:12.2f}")

        realtime_warmup = 100
        dual_started: list[float] = []

        def realtime_done() -> bool:
            if not dual_started and any(e["phase"] == "dual" for e in probe.episodes):
                dual_started.append(time.monotonic())
            return bool(dual_started) and time.monotonic() - dual_started[0] > args.realtime_seconds

        ros_run(probe, env, logs, "realtime", {"warmup_steps": realtime_warmup}, realtime_done,
                args.realtime_seconds + 120)
        dual = [e for e in probe.episodes if e["phase"] == "dual"]
        status = probe.status
        wall = dual[-1]["wall_time"] - dual[0]["wall_time"]
        print(f"\nrealtime mode, sim at 50 Hz, policy training in its thread ({len(dual)} dual episodes, "
              f"{wall:.0f} s):")
        print(f"control latency state->command: p50 {float(status['latency_p50_ms']):.2f} ms, "
              f"p99 {float(status['latency_p99_ms']):.2f} ms over the last {status['latency_samples']} commands")
        sim_span = dual[-1]["sim_time"] - dual[0]["sim_time"]
        ticks_per_episode = sim_span / 0.02 / (len(dual) - 1)
        print(f"env steps/s while training: {(len(dual) - 1) * EPISODE_STEPS / wall:.1f}; the sim ran at "
              f"{sim_span / wall * 50:.1f} Hz (50 asked), {ticks_per_episode - EPISODE_STEPS:.1f} sim ticks per "
              f"episode outside it (the reset is one; reset request -> first command p50 "
              f"{status['reset_p50_ms']} ms); training backlog at the end: {status['training_backlog']} episodes")
        losses = [e["losses"]["flow_loss"] for e in dual if e["losses"]["flow_loss"] is not None]
        print(f"dual episodes trained: {len(losses)} of {len(dual)} (flow_loss mean {np.mean(losses):.3g})")
    finally:
        probe.node.destroy_node()
        rclpy.try_shutdown()
    print(f"\nnode logs: {logs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
