"""Fault-tolerance table: SIGKILL each process at a random moment of the dual phase, restart it, measure what was lost.

Run from the repository root (about 1 min per run on 2 busy cores):
  .venv/bin/python bench/fault_tolerance_table.py [--repeats 2] [--targets sim policy fault_injector recorder main_job]

Each run for a node starts the system as the main job does (main_job.children.node_command with the config/
files: recorder, sim in lockstep, fault injector, policy with a warm-up of 300 steps and a checkpoint
every 10 episodes), switches on actuator_damage once the dual phase has begun, waits a random
1-6 s, SIGKILLs the node's process group and restarts it with the same command (the recorder into
a new bag: an existing output is refused), the documented reaction. Measured: the longest gap
between two sim steps around the kill (control stopped that long), beside the longest of the 20 s
before the kill (the lockstep sim waits while the policy trains after each episode), seconds from
the kill to the next episode record, training episodes published but in no bag, the bag time lost (the killed
bag's newest message before the kill; for the recorder also the gap until the new bag's first),
learning progress lost (the policy's env steps before the kill minus those it resumed from), and
the fault state afterwards (the sim's actuator_scale 5 episodes after the restart, and what
fault_events says). For the main job: the job itself is killed (a short `main_job` run); measured
are how long its nodes outlive it and what its bag holds. Repetitions are few (CPU heavy).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(REPO_ROOT / "test"))

import rclpy  # noqa: E402
from rcl_interfaces.srv import GetParameters  # noqa: E402
from rclpy.parameter import parameter_value_to_python  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from ros_helpers import node_processes_on_domain  # noqa: E402
from winflow_common import graph  # noqa: E402
from winflow_common.graph import call_service  # noqa: E402
from winflow_common.processes import StopRequest  # noqa: E402
from winflow_ros.main_job.children import Child, config_dir, node_command, run_environment  # noqa: E402
from winflow_ros.main_job.monitor import FAULT_SERVICE, MATCHED_SERVICE, PAUSE_SERVICE, Monitor  # noqa: E402

WARMUP = 300
CHECKPOINT_EVERY = 10  # episodes (500 env steps): the policy's periodic checkpoints in these runs
FAULT = "actuator_damage"
AFTER_RESTART_EPISODES = 5
TARGETS = ("sim", "policy", "fault_injector", "recorder", "main_job")


def bag_episodes(bag: Path) -> tuple[list[dict], int | None, int | None]:
    """Training episode records in a bag (as left), and its oldest and newest receive time (ns)."""
    from rosbags.highlevel import AnyReader

    records, first, last = [], None, None
    with AnyReader([bag]) as reader:
        for connection, timestamp, raw in reader.messages():
            first = timestamp if first is None else min(first, timestamp)
            last = timestamp if last is None else max(last, timestamp)
            if connection.topic == "/learning/episode":
                record = json.loads(reader.deserialize(raw, connection.msgtype).data)
                if not record.get("evaluation") and record.get("phase") != "pretrain":
                    records.append(record)
    return records, first, last


class System:
    """The four node processes of a run, a monitor node (main_job.monitor.Monitor) and a joint_states clock."""

    def __init__(self, out: Path, domain: int) -> None:
        self.out = out
        self.env = run_environment(domain)
        os.environ.update({k: self.env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
        configs = config_dir()
        self.overrides = {
            "recorder": {"output": out / "bag", "storage": "mcap"},
            "sim": {"mode": "lockstep", "seed": 0},
            "fault_injector": {},
            "policy": {"mode": "lockstep", "variant": "winflownets", "seed": 0, "warmup_steps": WARMUP,
                       "checkpoint_dir": out / "checkpoints", "checkpoint_every_episodes": CHECKPOINT_EVERY},
        }
        self.specs = {spec.key: spec for spec in graph.NODES}
        self.configs = configs
        self.children: dict[str, Child] = {}
        self.bags = [out / "bag"]
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        self.monitor = Monitor(StopRequest())
        self.joint_times: list[tuple[float, int]] = []  # (wall time, stamp): the sim republishes idle states
        self.monitor.node.create_subscription(JointState, "joint_states", lambda m: self.joint_times.append(
            (time.time(), m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)), 100)
        self._sim_params = self.monitor.node.create_client(GetParameters, "/reacher_sim/get_parameters")

    def child(self, key: str, generation: int = 0) -> Child:
        spec = self.specs[key]
        command = node_command(spec.module, self.configs / spec.params_file, self.overrides[key])
        return Child(key, command, self.out / f"{key}{generation}.log")

    def start(self) -> None:
        m = self.monitor
        for key in ("recorder", "sim", "fault_injector"):
            self.children[key] = self.child(key)
            self.children[key].start(self.env)
            if key == "recorder":
                self.wait("the recorder", lambda: m.service_ready(MATCHED_SERVICE))
        self.wait("sim and injector", lambda: m.service_ready(PAUSE_SERVICE)
                  and m.service_ready(FAULT_SERVICE))
        m.pause_sim(True)
        self.children["policy"] = self.child("policy")
        self.children["policy"].start(self.env)
        self.wait("the policy", lambda: m.node.count_publishers(f"/{graph.EPISODES.name}") > 0)
        self.wait("the recorder to hear everyone", m.recorder_hears_everyone)
        m.pause_sim(False)

    def wait(self, what: str, predicate, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out waiting for {what}")
            self.monitor.spin(0.05)

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.monitor.spin(0.05)

    def actuator_scale(self) -> list[float] | None:
        try:
            response = call_service(self._sim_params, GetParameters.Request(names=["actuator_scale"]),
                                    self.monitor.spin, 10.0)
        except Exception:  # noqa: BLE001 - no sim answering is a result
            return None
        return [round(v, 3) for v in parameter_value_to_python(response.values[0])]

    def stop(self) -> None:
        for key in ("policy", "fault_injector", "sim", "recorder"):
            if key in self.children:
                self.children[key].stop()
        self.monitor.close()
        rclpy.try_shutdown()


def run_node_target(target: str, rng: random.Random, out: Path, domain: int) -> dict:
    system = System(out, domain)
    m = system.monitor
    try:
        system.start()
        system.wait("the dual phase", lambda: bool(m.episodes) and m.episodes[-1].phase == "dual"
                    and m.episodes[-1].env_steps >= WARMUP + 2 * CHECKPOINT_EVERY * 50, 300)
        m.set_fault(FAULT)
        system.wait("the switch on fault_events", lambda: any(e.fault == FAULT for e in m.fault_events))
        system.spin_for(rng.uniform(1.0, 6.0))
        damaged = system.actuator_scale()
        before = [e for e in m.episodes if not e.evaluation]
        killed = system.children[target]
        os.killpg(killed.process.pid, signal.SIGKILL)
        killed_at = time.time()
        killed.process.wait(timeout=10)
        killed._log.close()
        if target == "recorder":
            system.overrides["recorder"] = dict(system.overrides["recorder"], output=out / "bag_after_restart")
            system.bags.append(out / "bag_after_restart")
        seen = len(m.episodes)
        system.children[target] = system.child(target, 1)
        system.children[target].start(system.env)
        system.wait("an episode after the restart", lambda: len(m.episodes) > seen, 180)
        resumed_at = time.time()
        first_after = next(e for e in m.episodes[seen:] if not e.evaluation) if any(
            not e.evaluation for e in m.episodes[seen:]) else m.episodes[seen]
        system.wait("episodes after the restart", lambda: sum(1 for e in m.episodes[seen:] if not e.evaluation)
                    >= AFTER_RESTART_EPISODES, 180)
        scale_after = system.actuator_scale()
        last_fault = m.fault_events[-1].fault if m.fault_events else None
    finally:
        system.stop()
    gaps, baseline, last_step = [], [], None  # wall seconds without a new sim step (idle states are republished)
    for wall, stamp in system.joint_times:
        if last_step is None or stamp != last_step[1]:  # a new stamp (a restarted sim starts at 0)
            if last_step is not None and killed_at - 1 <= wall <= resumed_at + 5:
                gaps.append(wall - last_step[0])
            elif last_step is not None and killed_at - 20 <= wall < killed_at - 1:
                baseline.append(wall - last_step[0])  # lockstep waits while the policy trains after an episode
            last_step = (wall, stamp)
    published = {(e["env_steps"], round(e["wall_time"], 3)) for e in
                 [json.loads(r.to_json()) for r in m.episodes if not r.evaluation and r.phase != "pretrain"]}
    in_bags, bag_ends = set(), []
    for bag in system.bags:
        records, first, last = bag_episodes(bag)
        in_bags |= {(r["env_steps"], round(r["wall_time"], 3)) for r in records}
        bag_ends.append((first, last))
    last_before = before[-1].env_steps if before else 0
    row = {
        "target": target,
        "control_gap_s": round(max(gaps, default=0.0), 2),
        "gap_before_kill_s": round(max(baseline, default=0.0), 2),  # the longest in the 20 s before: training
        "next_episode_s": round(resumed_at - killed_at, 1),
        "episodes_not_in_bag": len(published - in_bags),
        "bag_end_before_kill_s": round(killed_at - bag_ends[0][1] * 1e-9, 2),
        "new_bag_starts_after_kill_s": (round(bag_ends[1][0] * 1e-9 - killed_at, 1) if len(bag_ends) > 1 else None),
        "steps_lost": max(0, last_before - (first_after.env_steps - 50)) if target == "policy" else 0,
        "fault_before": damaged, "fault_after": scale_after, "fault_events_last": last_fault,
        "fault_kept": damaged is not None and scale_after == damaged,
    }
    return row


def run_main_job(rng: random.Random, out: Path, domain: int) -> dict:
    """SIGKILL the main job in its dual phase: do its nodes go, is its bag readable?"""
    command = [sys.executable, "-m", "winflow_ros.main_job", "--steps", "3000", "--warmup-steps", str(WARMUP),
               "--fault", FAULT, "--fault-at", "0.3", "--domain-id", str(domain), "--out", str(out)]
    env = dict(run_environment(domain))
    log = open(out.parent / f"{out.name}_main_job.log", "wb")
    job = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 400
    log_path = Path(log.name)
    while "switched on at" not in log_path.read_text(errors="replace"):
        if time.monotonic() > deadline or job.poll() is not None:
            raise RuntimeError(f"main job did not reach the fault switch:\n{log_path.read_text()[-2000:]}")
        time.sleep(0.2)
    time.sleep(rng.uniform(1.0, 6.0))
    job.send_signal(signal.SIGKILL)
    killed_at = time.time()
    job.wait()
    log.close()
    while node_processes_on_domain(str(domain)) and time.time() - killed_at < 30:
        time.sleep(0.1)
    nodes_gone_s = time.time() - killed_at
    leftover = node_processes_on_domain(str(domain))
    for pid, _ in leftover:
        os.kill(pid, signal.SIGKILL)
    records, _, last = bag_episodes(out / "bag")
    return {"target": "main_job", "nodes_gone_s": round(nodes_gone_s, 1), "nodes_left": len(leftover),
            "bag_readable": True, "bag_episodes": len(records), "bag_end_before_kill_s": round(killed_at - last * 1e-9, 2),
            "last_env_steps_in_bag": records[-1]["env_steps"] if records else None,
            "checkpoint": (out / "checkpoints" / "winflow_policy.ckpt").exists()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--targets", nargs="+", default=list(TARGETS), choices=TARGETS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "224")))
    args = parser.parse_args()
    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="fault_tolerance_"))
    print(f"work folder {work}", flush=True)
    rows = []
    for target in args.targets:
        for repeat in range(args.repeats):
            out = work / f"{target}{repeat}"
            out.mkdir()
            started = time.monotonic()
            try:
                row = (run_main_job(rng, out, args.domain_id) if target == "main_job"
                       else run_node_target(target, rng, out, args.domain_id))
            except Exception as error:  # noqa: BLE001 - a failed run is a row too
                row = {"target": target, "error": f"{type(error).__name__}: {error}"[:300]}
            row["run_s"] = round(time.monotonic() - started)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
