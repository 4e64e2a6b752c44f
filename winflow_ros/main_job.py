"""The main job: one online WINFlowNets run on the simulated arm with a fault switch, then its report.

    python -m winflow_ros.main_job --steps 30000 --fault actuator_damage --out runs/demo

Starts the recorder first, then the sim (lockstep), the fault injector and the policy, each as its
own process with the config/ parameter files (`--ros-args --params-file`), all on this job's
ROS_DOMAIN_ID with discovery on localhost. The sim stays paused until the recorder has matched
every publisher, so the bag holds the run from its first message. The policy trains online
(warm-up, then dual training); at `--fault-at` of the budget the job switches the fault through the
fault injector's parameter service (as `ros2 param set` does). At `--steps` env steps it saves the
agent, stops every process (SIGINT, wait, SIGKILL) and writes the report from the bag. Output:
<out>/bag (rosbag2, MCAP), <out>/learning_curve.png, <out>/report.md, <out>/arm_clip.mp4 and .png (the
arm before and after the fault; --no-clip: none), <out>/tensorboard (--tensorboard), <out>/logs/*.log,
<out>/run.json (the command and every node command line) and <out>/checkpoints/winflow_policy.ckpt
(the final agent; periodic ones on the way). docs/policy.md has the details.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO

import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

from sim_bridge.faults import FAULT_NAMES
from winflow_common import graph
from winflow_common.graph import EpisodeRecord, FaultEventRecord, ServiceError, call_service, qos
from winflow_common.processes import StopRequest, catch_stop_signals, start_process_group, stop_process_group
from winflow_ros.analysis import BagError, analyze
from winflow_ros.flownets.config import VARIANTS, WINFlowNetsConfig
from winflow_common.progress import Progress, duration

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "winflow_ros"
STOP_TIMEOUT = 15.0  # s for a process to exit after SIGINT before it is killed
START_TIMEOUT = 60.0  # s for a process to show up on the graph
CHECKPOINT_EVERY = 100  # episodes between the policy's periodic checkpoints (5000 env steps)
STALL_TIMEOUT = 180.0  # s without a finished episode before the run counts as stuck
PROGRESS_PERIOD = 10.0  # s between two progress lines at most
DEFAULT_STEPS = 30_000  # F acts from 2k steps and is well off the zero-torque level by the fault at 15k
# The services this job calls, on the nodes of graph.NODES.
FAULT_SERVICE = f"/{graph.NODE['fault_injector'].name}/set_parameters"
PAUSE_SERVICE = f"/{graph.NODE['sim'].name}/pause"
MATCHED_SERVICE = f"/{graph.NODE['recorder'].name}/matched_publishers"
SAVE_SERVICE = f"/{graph.NODE['policy'].name}/save_checkpoint"


class RunError(RuntimeError):
    """The run cannot go on; the message says which part failed."""


class Interrupted(Exception):
    """SIGINT or SIGTERM reached the job: stop the nodes in order and report what was recorded."""


def config_dir() -> Path:
    """config/ of the source tree, or of the installed package (share/winflow_ros/config)."""
    source = REPO_ROOT / "config"
    if source.is_dir():
        return source
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory(PACKAGE)) / "config"


def default_warmup(steps: int) -> int:
    """The learning core's warm-up, at most a fifth of the budget, in whole episodes (50 steps)."""
    return max(50, min(WINFlowNetsConfig().warmup_steps, round(steps * 0.2 / 50) * 50))


@dataclass
class Child:
    """One node process, in its own process group, its output in a log file."""

    name: str
    command: list[str]
    log_path: Path
    process: subprocess.Popen = field(init=False)
    _log: IO[bytes] = field(init=False)

    def start(self, env: dict[str, str]) -> None:
        self._log = open(self.log_path, "wb")
        self.process = start_process_group(self.command, env, self._log)

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self) -> int:
        """SIGINT (a clean rclpy shutdown), SIGKILL if it does not exit within STOP_TIMEOUT; the exit code."""
        stop_process_group(self.process, STOP_TIMEOUT, on_kill=lambda: print(
            f"[main_job] {self.name} did not stop on SIGINT within {STOP_TIMEOUT:.0f} s; killing it"))
        self._log.close()
        return self.process.returncode

    def log_tail(self, lines: int = 15) -> str:
        self._log.flush()
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])


def node_command(module: str, params_file: Path, overrides: dict[str, object]) -> list[str]:
    """`python -m module --ros-args --params-file FILE -p name:=value ...`."""
    command = [sys.executable, "-m", module, "--ros-args", "--params-file", str(params_file)]
    for name, value in overrides.items():
        command += ["-p", f"{name}:={ros_parameter_text(value)}"]
    return command


def ros_parameter_text(value: object) -> str:
    """A value as `-p name:=TEXT` parses it back with its type: floats always carry a '.' (1.0e-05, not 1e-05)."""
    if isinstance(value, float):
        mantissa, _, exponent = repr(value).partition("e")
        if "." not in mantissa:
            mantissa += ".0"
        return mantissa + (f"e{exponent}" if exponent else "")
    return str(value)


def learning_overrides(path: Path | None) -> dict[str, object]:
    """The policy's learning parameters from a WINFlowNetsConfig YAML file (--learning-config); {} without one.

    seed, variant and warmup_steps are left out: the job's own options set them.
    """
    if path is None:
        return {}
    values = WINFlowNetsConfig.from_yaml(path).to_dict()
    return {name: value for name, value in values.items() if name not in ("seed", "variant", "warmup_steps")}


def run_environment(domain_id: int) -> dict[str, str]:
    """This job's environment for itself and every child: own domain, discovery on localhost only."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    return env


class Monitor:
    """The job's own ROS node: follows learning/episode and fault_events, sets the fault, checks the graph."""

    def __init__(self, stop_request: StopRequest) -> None:
        self._stop_request = stop_request
        self.node = rclpy.create_node("winflow_main_job")
        self.episodes: list[EpisodeRecord] = []
        self.fault_events: list[FaultEventRecord] = []
        self.node.create_subscription(String, graph.EPISODES.name, self._on_episode, 100)
        self.node.create_subscription(String, graph.FAULT_EVENTS.name, self._on_fault_event, qos(graph.FAULT_EVENTS))
        self._set_parameters = self.node.create_client(SetParameters, FAULT_SERVICE)
        self._pause = self.node.create_client(SetBool, PAUSE_SERVICE)
        self._matched = self.node.create_client(Trigger, MATCHED_SERVICE)
        self._save = self.node.create_client(Trigger, SAVE_SERVICE)

    def _on_episode(self, msg) -> None:
        self.episodes.append(EpisodeRecord.from_json(msg.data))

    def _on_fault_event(self, msg) -> None:
        self.fault_events.append(FaultEventRecord.from_json(msg.data))

    def spin(self, seconds: float) -> None:
        """Handle what arrives within `seconds`; Interrupted once a stop signal came."""
        rclpy.spin_once(self.node, timeout_sec=seconds)
        if self._stop_request:
            raise Interrupted(self._stop_request.name)

    def service_ready(self, service: str) -> bool:
        return any(name == service for name, _ in self.node.get_service_names_and_types())

    def _call(self, client, request, timeout: float = 10.0):
        try:
            return call_service(client, request, self.spin, timeout)
        except ServiceError as error:
            raise RunError(str(error)) from None

    def set_fault(self, fault: str) -> None:
        """What `ros2 param set /fault_injector fault <fault>` does; RunError if refused."""
        request = SetParameters.Request(parameters=[Parameter("fault", value=fault).to_parameter_msg()])
        result = self._call(self._set_parameters, request).results[0]
        if not result.successful:
            raise RunError(f"the fault injector refused fault {fault!r}: {result.reason}")

    def pause_sim(self, paused: bool) -> None:
        if not self._call(self._pause, SetBool.Request(data=paused)).success:
            raise RunError(f"the sim refused pause={paused}")

    def save_checkpoint(self) -> str:
        """The policy's ~/save_checkpoint; its answer (RunError if it failed)."""
        response = self._call(self._save, Trigger.Request(), timeout=60.0)
        if not response.success:
            raise RunError(f"the policy did not save its checkpoint: {response.message}")
        return response.message

    def recorder_hears_everyone(self) -> bool:
        """True once the recorder has matched, on every topic it records, each publisher this node sees."""
        matched = json.loads(self._call(self._matched, Trigger.Request()).message)
        return all(count >= self.node.count_publishers(topic) for topic, count in matched.items())

    def close(self) -> None:
        self.node.destroy_node()


def wait_for(what: str, predicate, monitor: Monitor, children: list[Child], timeout: float = START_TIMEOUT) -> None:
    """Spin until predicate() holds; RunError if a child dies or time runs out."""
    deadline = time.monotonic() + timeout
    while not predicate():
        for child in children:
            if not child.alive():
                raise RunError(f"{child.name} exited with code {child.process.returncode} while waiting for {what}:\n"
                               f"{child.log_tail()}")
        if time.monotonic() > deadline:
            raise RunError(f"timed out after {timeout:.0f} s waiting for {what}")
        monitor.spin(0.1)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m winflow_ros.main_job", description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS, help=f"env steps of the run (default {DEFAULT_STEPS})")
    parser.add_argument("--warmup-steps", type=int,
                        help="warm-up env steps (default: the learning core's, at most a fifth of --steps)")
    parser.add_argument("--fault", choices=FAULT_NAMES, default="actuator_damage",
                        help="fault switched on at --fault-at (settings from config/fault_injector.yaml); "
                             "none: no switch")
    parser.add_argument("--fault-at", type=float, default=0.5, help="fraction of --steps at which the fault switches")
    parser.add_argument("--variant", choices=VARIANTS, default="winflownets")
    parser.add_argument("--learning-config", type=Path,
                        help="YAML of learning-core fields for the policy, e.g. config/winflownets_paper.yaml "
                             "(default: config/policy.yaml's); --variant, --seed and --warmup-steps still apply")
    parser.add_argument("--seed", type=int, default=0, help="seed of the policy and the sim")
    parser.add_argument("--out", type=Path, help="output directory (default: runs/<date_time>)")
    parser.add_argument("--domain-id", type=int,
                        help="ROS_DOMAIN_ID of this run (default: the exported ROS_DOMAIN_ID, else 201 + pid %% 30)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage")
    parser.add_argument("--no-clip", dest="clip", action="store_false",
                        help="no rendered clip of the arm before and after the fault in the report")
    parser.add_argument("--tensorboard", action="store_true",
                        help="the policy writes TensorBoard scalars to <out>/tensorboard (tensorboard --logdir ...)")
    args = parser.parse_args(argv)
    if args.steps < 50:
        parser.error("--steps must be at least one episode (50)")
    if not 0.0 < args.fault_at < 1.0:
        parser.error("--fault-at must lie in (0, 1)")
    try:
        args.learning_overrides = learning_overrides(args.learning_config)
    except (OSError, ValueError) as error:
        parser.error(f"--learning-config: {error}")
    if args.warmup_steps is None:
        args.warmup_steps = default_warmup(args.steps)
    if args.warmup_steps < 0:
        parser.error("--warmup-steps must be >= 0")
    args.domain_source = "--domain-id"
    if args.domain_id is None:
        args.domain_id, args.domain_source = default_domain(os.environ.get("ROS_DOMAIN_ID"))
    if not 0 <= args.domain_id <= 232:
        parser.error(f"the ROS domain ({args.domain_source}: {args.domain_id}) must lie in 0..232")
    args.out = args.out or Path("runs") / datetime.now().strftime("%Y%m%d_%H%M%S")
    if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        parser.error(f"--out {args.out} exists and is not an empty folder; choose a new one")
    return args


def default_domain(exported: str | None) -> tuple[int, str]:
    """The run's ROS domain without --domain-id, and why: the exported ROS_DOMAIN_ID (a ROS user's own
    choice), else one of 201..230 from the pid, apart from other runs and from the default domain 0."""
    if exported is not None and exported.strip():
        try:
            return int(exported), "the exported ROS_DOMAIN_ID"
        except ValueError:
            return 201 + os.getpid() % 30, f"the exported ROS_DOMAIN_ID {exported!r} is no number: 201 + pid % 30"
    return 201 + os.getpid() % 30, "no ROS_DOMAIN_ID exported: 201 + pid % 30"


def repository_relative(command: list[str]) -> str:
    """The command line with every argument that is a path under the repository (also the value of a
    `name:=path` parameter) written relative to it, so run.json holds no machine's folders."""
    def relative(argument: str) -> str:
        name, separator, value = argument.rpartition(":=")
        path = Path(value)
        if path.is_absolute() and path.is_relative_to(REPO_ROOT):
            return f"{name}{separator}{path.relative_to(REPO_ROOT)}"
        return argument
    return shlex.join(relative(argument) for argument in command)


class PhaseClock:
    """Env steps per second within the current phase, for the progress line's rate and ETA.

    The phases run at very different rates (uniform warm-up actions train only G), so a rate over the
    whole run misjudges the rest of it.
    """

    def __init__(self) -> None:
        self.phase: str | None = None
        self._start: tuple[float, int] = (0.0, 0)

    def rate(self, episode: dict, now: float) -> float | None:
        """The current phase's rate after this episode; None until the phase has two episodes."""
        if episode.phase != self.phase:
            self.phase, self._start = episode.phase, (now, episode.env_steps)
            return None
        started, steps = self._start
        return (episode.env_steps - steps) / (now - started) if now > started else None


# Dual training runs several times slower than the warm-up (uniform actions, G trains alone): measured
# 350 vs 44-63 env steps/s (README) and 115 vs 14 beside other jobs, so about 1/7 of the warm-up's rate.
DUAL_SLOWDOWN = 7.0


def whole_run_eta(episode: EpisodeRecord, steps: int, warmup_steps: int, rate: float) -> tuple[float, str]:
    """Seconds left in the whole run at the current phase's rate, and what the estimate rests on.

    In the warm-up the dual steps still to come are counted at rate / DUAL_SLOWDOWN; in dual training
    at the dual rate (which includes the evaluation rounds' time).
    """
    left = max(0, steps - episode.env_steps)
    if episode.phase == "dual":
        return left / rate, "at the dual-phase rate"
    warmup_left = min(left, max(0, warmup_steps - episode.env_steps))
    dual_left = left - warmup_left
    return (warmup_left / rate + dual_left * DUAL_SLOWDOWN / rate,
            f"dual phase estimated at 1/{DUAL_SLOWDOWN:g} of this rate")


def _progress(episode: EpisodeRecord, steps: int, rate: float | None, warmup_steps: int = 0) -> str:
    losses = " ".join(f"{k} {v:.3g}" for k, v in episode.losses.items() if v is not None and k.endswith("loss"))
    if not rate:
        pace = "rate: measuring"
    else:
        eta, basis = whole_run_eta(episode, steps, warmup_steps, rate)
        pace = f"{rate:.0f} steps/s ({episode.phase}) | eta {duration(eta)} for the whole run ({basis})"
    return (f"[main_job] {episode.env_steps}/{steps} env steps | episode {episode.episode} | "
            f"phase {episode.phase}{' (evaluation)' if episode.evaluation else ''} | "
            f"return {episode.episode_return:.2f} | {losses} | {pace}")


def run(args: argparse.Namespace) -> int:
    """The whole job; 0 when the run and its report are complete."""
    out = args.out.resolve()
    bag = out / "bag"
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = run_environment(args.domain_id)
    # rclpy.init() reads these: this job's own node joins the run's graph only.
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    configs = config_dir()
    fault_step = round(args.steps * args.fault_at) if args.fault != "none" else None
    overrides: dict[str, dict[str, object]] = {
        "recorder": {"output": bag, "storage": args.storage},
        "sim": {"mode": "lockstep", "seed": args.seed},
        "fault_injector": {},
        "policy": {**args.learning_overrides,
                   "mode": "lockstep", "variant": args.variant, "seed": args.seed, "warmup_steps": args.warmup_steps,
                   "checkpoint_dir": out / "checkpoints", "checkpoint_every_episodes": CHECKPOINT_EVERY,
                   **({"tensorboard_dir": out / "tensorboard"} if args.tensorboard else {})},
    }
    children = {spec.key: Child(spec.key, node_command(spec.module, configs / spec.params_file, overrides[spec.key]),
                                logs / f"{spec.key}.log") for spec in graph.NODES}
    (out / "run.json").write_text(json.dumps({
        # Paths under the repository are relative to it; the job's own arguments to the folder it ran in.
        "cwd": repository_relative([os.getcwd()]),
        "command": repository_relative([sys.executable, "-m", "winflow_ros.main_job", *sys.argv[1:]]),
        "steps": args.steps, "warmup_steps": args.warmup_steps, "fault": args.fault, "fault_at": args.fault_at,
        "fault_step": fault_step, "variant": args.variant, "seed": args.seed, "domain_id": args.domain_id,
        "nodes": {name: repository_relative(child.command) for name, child in children.items()},
    }, indent=2))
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
            status = train(args, monitor, started, fault_step)
            print(f"[main_job] policy: {monitor.save_checkpoint()}")
        except RunError as error:
            print(f"[main_job] error: {error}", file=sys.stderr)
            status = 1
        except Interrupted as stop:
            print(f"[main_job] {stop}: stopping the nodes, reporting what was recorded")
            status = 128 + int(stop_request.signum)
        finally:
            for child in reversed(started):  # policy first, recorder last, so the bag holds everything
                code = child.stop()
                print(f"[main_job] stopped {child.name} (exit code {code})")
                if code != 0:
                    print(f"[main_job] error: {child.name} did not stop cleanly; the end of its log:\n"
                          f"{child.log_tail()}", file=sys.stderr)
                    status = status or 1
            monitor.close()
            rclpy.try_shutdown()
    if not bag.exists():
        return status or 1
    try:
        png, report, summary = analyze(bag, out, clip=args.clip)
    except BagError as error:
        print(f"[main_job] error: no report: {error}", file=sys.stderr)
        return status or 1
    with open(report, "a") as stream:
        stream.write(f"\n## Run\n\n```\n{json.loads((out / 'run.json').read_text())['command']}\n```\n\n"
                     f"Node processes and their parameters: `run.json`; logs: `logs/`.\n")
    print(f"[main_job] report {report}, learning curve {png}")
    for fault in summary.faults:
        detected = ("not detected" if fault.detection_delay is None
                    else f"detected after {fault.detection_delay} steps")
        if fault.reference is None:
            recovered = "no reference level to recover to"
        elif fault.steps_to_recover is None:
            recovered = f"not recovered to {fault.threshold:.2f} ({fault.reference_kind} level {fault.reference:.2f})"
        else:
            recovered = (f"recovered to {fault.threshold:.2f} ({fault.reference_kind} level {fault.reference:.2f}) "
                         f"in {fault.steps_to_recover} steps")
        print(f"[main_job] fault {fault.event.fault} at {fault.env_steps} steps: {detected}, {recovered}")
    if summary.false_alarms:
        print(f"[main_job] fault monitor: {summary.false_alarms} detection(s) before the first fault (false alarms)")
    print(f"[main_job] final performance {summary.final_mean:.2f} ± {summary.final_std:.2f} "
          f"(last {summary.final_count} {summary.series} {summary.unit})")
    return status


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
                display.show(_progress(latest, args.steps, rate, args.warmup_steps), latest.env_steps / args.steps)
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


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
