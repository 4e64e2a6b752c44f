"""The main job's run: start the nodes in order, follow the training and switch the fault, stop them, report.

Ctrl-C or SIGTERM stops the nodes in order (policy first, recorder last) and the report is still
written from what was recorded.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import rclpy
from rclpy.signals import SignalHandlerOptions

from winflow_common import graph
from winflow_common.processes import catch_stop_signals
from winflow_common.progress import Progress
from winflow_ros.main_job.children import Child, config_dir, node_command, repository_relative, run_environment
from winflow_ros.main_job.monitor import (
    FAULT_SERVICE, MATCHED_SERVICE, PAUSE_SERVICE, Interrupted, Monitor, RunError, wait_for,
)
from winflow_ros.main_job.pace import PhaseClock, progress_line
from winflow_ros.main_job.report import write_report

CHECKPOINT_EVERY = 100  # episodes between the policy's periodic checkpoints (5000 env steps)
STALL_TIMEOUT = 180.0  # s without a finished episode before the run counts as stuck
PROGRESS_PERIOD = 10.0  # s between two progress lines at most


def node_overrides(args: argparse.Namespace, out: Path) -> dict[str, dict[str, object]]:
    """The parameters each node gets on its command line over its config/ file (`-p name:=value`)."""
    return {
        "recorder": {"output": out / "bag", "storage": args.storage},
        "sim": {"mode": "lockstep", "seed": args.seed},
        "fault_injector": {},
        "policy": {**args.learning_overrides,
                   "mode": "lockstep", "variant": args.variant, "seed": args.seed, "warmup_steps": args.warmup_steps,
                   "checkpoint_dir": out / "checkpoints", "checkpoint_every_episodes": CHECKPOINT_EVERY,
                   **({"tensorboard_dir": out / "tensorboard"} if args.tensorboard else {})},
    }


def write_run_json(args: argparse.Namespace, out: Path, fault_step: int | None, children: dict[str, Child]) -> None:
    """<out>/run.json: the job's command and every node's command line, for the report and a rerun."""
    (out / "run.json").write_text(json.dumps({
        # Paths under the repository are relative to it; the job's own arguments to the folder it ran in.
        "cwd": repository_relative([os.getcwd()]),
        "command": repository_relative([sys.executable, "-m", "winflow_ros.main_job", *sys.argv[1:]]),
        "steps": args.steps, "warmup_steps": args.warmup_steps, "fault": args.fault, "fault_at": args.fault_at,
        "fault_step": fault_step, "variant": args.variant, "seed": args.seed, "domain_id": args.domain_id,
        "nodes": {name: repository_relative(child.command) for name, child in children.items()},
    }, indent=2))


def run(args: argparse.Namespace) -> int:
    """The whole job; 0 when the run and its report are complete."""
    out = args.out.resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = run_environment(args.domain_id)
    # rclpy.init() reads these: this job's own node joins the run's graph only.
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    configs = config_dir()
    fault_step = round(args.steps * args.fault_at) if args.fault != "none" else None
    overrides = node_overrides(args, out)
    children = {spec.key: Child(spec.key, node_command(spec.module, configs / spec.params_file, overrides[spec.key]),
                                logs / f"{spec.key}.log") for spec in graph.NODES}
    write_run_json(args, out, fault_step, children)
    print(f"[main_job] ROS_DOMAIN_ID={args.domain_id} ({args.domain_source}), output {out}; {args.steps} env steps, warm-up "
          f"{args.warmup_steps}, variant {args.variant}, "
          + (f"fault {args.fault} at {fault_step} env steps" if fault_step is not None else "no fault"))

    # Ctrl-C or SIGTERM: the nodes are stopped in order and the report is still written.
    with catch_stop_signals() as stop_request:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        monitor = Monitor(stop_request)
        started: list[Child] = []
        status = 0
        try:
            start_nodes(children, env, monitor, started, out / "bag")
            status = train(args, monitor, started, fault_step)
            print(f"[main_job] policy: {monitor.save_checkpoint()}")
        except RunError as error:
            print(f"[main_job] error: {error}", file=sys.stderr)
            status = 1
        except Interrupted as stop:
            print(f"[main_job] {stop}: stopping the nodes, reporting what was recorded")
            status = 128 + int(stop_request.signum)
        finally:
            if not stop_nodes(started):
                status = status or 1
            monitor.close()
            rclpy.try_shutdown()
    if not write_report(out, clip=args.clip):
        return status or 1
    return status


def start_nodes(children: dict[str, Child], env: dict[str, str], monitor: Monitor, started: list[Child],
                bag: Path) -> None:
    """Recorder, then sim and fault injector, then the policy (each appended to `started` as it starts);
    the sim stays paused until the recorder hears every publisher."""
    recorder = children["recorder"]
    recorder.start(env)
    started.append(recorder)
    # Its service comes up after its subscriptions: then it is ready to record.
    wait_for("the recorder", lambda: monitor.service_ready(MATCHED_SERVICE), monitor, started)
    print(f"[main_job] recorder is up, writing {bag}")
    for name in ("sim", "fault_injector"):
        children[name].start(env)
        started.append(children[name])
    wait_for("the sim and the fault injector", lambda: monitor.service_ready(PAUSE_SERVICE)
             and monitor.service_ready(FAULT_SERVICE), monitor, started)
    # The paused sim holds the run until the recorder has matched every publisher of it.
    monitor.pause_sim(True)
    children["policy"].start(env)
    started.append(children["policy"])
    wait_for("the policy", lambda: monitor.node.count_publishers(f"/{graph.EPISODES.name}") > 0, monitor, started)
    wait_for("the recorder to hear every node", monitor.recorder_hears_everyone, monitor, started)
    monitor.pause_sim(False)
    print("[main_job] sim, fault injector and policy started, the recorder hears them all; training")


def stop_nodes(started: list[Child]) -> bool:
    """Stop the started nodes, policy first and recorder last (so the bag holds everything); False if one did
    not stop cleanly (its log tail printed)."""
    clean = True
    for child in reversed(started):
        code = child.stop()
        print(f"[main_job] stopped {child.name} (exit code {code})")
        if code != 0:
            print(f"[main_job] error: {child.name} did not stop cleanly; the end of its log:\n"
                  f"{child.log_tail()}", file=sys.stderr)
            clean = False
    return clean


def train(args: argparse.Namespace, monitor: Monitor, children: list[Child], fault_step: int | None) -> int:
    """Follow the policy's episodes; switch the fault at fault_step; return once --steps are done."""
    last_progress = last_episode_time = time.monotonic()
    clock = PhaseClock()
    display = Progress("main_job")
    switched = confirmed = False
    seen = 0
    while True:
        monitor.spin(0.1)
        now = time.monotonic()
        for child in children:
            if not child.alive():
                raise RunError(f"{child.name} exited with code {child.process.returncode}:\n{child.log_tail()}")
        if switched and not confirmed and any(e.fault == args.fault for e in monitor.fault_events):
            confirmed = True
            event = next(e for e in monitor.fault_events if e.fault == args.fault)
            print(f"{display.line_break}[main_job] fault_events: {args.fault!r} applied at sim time {event.sim_time}")
        if len(monitor.episodes) > seen:
            seen, last_episode_time = len(monitor.episodes), now
            latest = monitor.episodes[-1]
            done = latest.env_steps >= args.steps
            rate = clock.rate(latest, now)
            if display.terminal or seen % 10 == 0 or now - last_progress > PROGRESS_PERIOD or done:
                display.show(progress_line(latest, args.steps, rate, args.warmup_steps), latest.env_steps / args.steps)
                last_progress = now
            if done and display.terminal:
                print(flush=True)  # the bar's line ends
            if fault_step is not None and not switched and latest.env_steps >= fault_step:
                monitor.set_fault(args.fault)
                switched = True
                print(f"{display.line_break}[main_job] fault {args.fault!r} switched on at {latest.env_steps} env steps")
            if done:
                if switched and not confirmed:
                    raise RunError(f"the switch to {args.fault!r} never appeared on fault_events")
                return 0
        elif now - last_episode_time > STALL_TIMEOUT:
            raise RunError(f"no episode finished for {STALL_TIMEOUT:.0f} s; policy log:\n{children[-1].log_tail()}")
