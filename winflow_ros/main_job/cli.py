"""The main job: one online WINFlowNets run on the simulated arm with a fault switch, then its report.

    python -m winflow_ros.main_job --steps 30000 --fault actuator_damage --out runs/demo

The command line: every option, its default and its check, refused before anything starts;
winflow_ros.main_job.supervisor runs the job.
"""
from __future__ import annotations

import argparse
import os
from datetime import datetime
from pathlib import Path

from sim_bridge.faults import FAULT_NAMES
from winflow_ros.flownets.config import VARIANTS, WINFlowNetsConfig
from winflow_ros.main_job.supervisor import run

DEFAULT_STEPS = 30_000  # F acts from 2k steps and is well off the zero-torque level by the fault at 15k


def default_warmup(steps: int) -> int:
    """The learning core's warm-up, at most a fifth of the budget, in whole episodes (50 steps)."""
    return max(50, min(WINFlowNetsConfig().warmup_steps, round(steps * 0.2 / 50) * 50))


def learning_overrides(path: Path | None) -> dict[str, object]:
    """The policy's learning parameters from a WINFlowNetsConfig YAML file (--learning-config); {} without one.

    seed, variant and warmup_steps are left out: the job's own options set them.
    """
    if path is None:
        return {}
    values = WINFlowNetsConfig.from_yaml(path).to_dict()
    return {name: value for name, value in values.items() if name not in ("seed", "variant", "warmup_steps")}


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


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv))
