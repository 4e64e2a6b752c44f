"""`benchmark`: run a sweep (methods x conditions x seeds) or write the report of one.

    benchmark --methods winflownets cflownets sac --conditions normal --seeds 0 1 2 \\
        --steps 100000 --eval-every 5000 --out results/normal
    benchmark report --out results/normal

Also `python -m winflow_ros.benchmark ...`. Rerunning a sweep command resumes it. See docs/experiments.md.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

from winflow_ros.analysis import metrics
from winflow_ros.benchmark.report import ReportError, check_report, write_report
from winflow_ros.benchmark.results import ResultStore
from winflow_ros.benchmark.spec import (
    CONDITIONS, DEFAULT_EVAL_EPISODES, DEFAULT_EVAL_SEED, FLOWNET_METHODS, METHODS, ReplayReaction, RunSpec,
    flownets_spec_config,
)
from winflow_ros.benchmark.sweep import SweepError, run_sweep, validate_ray_address
from winflow_ros.flownets import WINFlowNetsConfig

# RunSpec fields as the options that set them, for error messages.
_SPEC_OPTIONS = {"normal_steps": "--steps", "fault_steps": "--fault-steps", "eval_every": "--eval-every"}
DEFAULTS: dict[str, Any] = {
    "methods": ["winflownets", "cflownets", "sac"],
    "conditions": ["normal"],
    "seeds": [0, 1, 2],
    "steps": 100_000,
    "fault_steps": None,  # = steps
    "eval_every": 1_000,  # steps / 100: the last 20 evaluations are the last 20% of training
}
# --quick: a smoke test of every stage in a few minutes; explicit options still win.
QUICK: dict[str, Any] = {
    "seeds": [0],
    "steps": 2_000,
    "fault_steps": 1_000,
    "eval_every": 250,
    "flownets_set": {"warmup_steps": 500, "pretrain_steps": 500, "pretrain_updates": 200},
}


def _int_at_least(minimum: int, wording: str) -> Callable[[str], int]:
    """An argparse type for whole numbers >= minimum; `wording` names the range in the error."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {wording}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {wording}, got {value}")
        return value

    return parse


_positive_int = _int_at_least(1, "a positive integer")
_non_negative_int = _int_at_least(0, "an integer >= 0")


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return value


def _assignment(text: str) -> tuple[str, Any]:
    """FIELD=VALUE with VALUE read as YAML (8 -> int, 1e-3 -> float, exp_dense -> str)."""
    name, separator, raw = text.partition("=")
    if not separator or not name.strip():
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, got {text!r}")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        raise argparse.ArgumentTypeError(f"cannot read the value of {text!r}") from None
    return name.strip(), value


def _add_metric_options(parser: argparse.ArgumentParser) -> None:
    defaults = metrics.SampleEfficiencySettings()
    group = parser.add_argument_group("sample efficiency (see docs/experiments.md)")
    group.add_argument("--se-window", type=_positive_int, default=defaults.window,
                       help=f"evaluations per moving window (default {defaults.window})")
    group.add_argument("--se-rel-tol", type=_non_negative_float, default=defaults.rel_tolerance,
                       help=f"band half-width as a fraction of |final performance| (default {defaults.rel_tolerance})")
    group.add_argument("--se-abs-tol", type=_non_negative_float, default=defaults.abs_tolerance,
                       help=f"smallest band half-width, in return units (default {defaults.abs_tolerance})")


def sweep_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="benchmark",
        description="Train and evaluate methods x conditions x seeds on the Reacher arm; rerun to resume. "
        "`benchmark report --out DIR` redraws the tables and plots of DIR.",
        epilog="Example: benchmark --methods winflownets cflownets sac --conditions normal --seeds 0 1 2 "
        "--steps 100000 --eval-every 5000 --out results/normal",
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder (runs/, checkpoints/, report/)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=None, metavar="METHOD",
                        help=f"of {', '.join(METHODS)} (default: {' '.join(DEFAULTS['methods'])})")
    parser.add_argument("--conditions", nargs="+", choices=CONDITIONS, default=None, metavar="CONDITION",
                        help=f"of {', '.join(CONDITIONS)} (default: {' '.join(DEFAULTS['conditions'])})")
    parser.add_argument("--seeds", nargs="+", type=_non_negative_int, default=None,
                        help=f"default: {' '.join(map(str, DEFAULTS['seeds']))}")
    parser.add_argument("--steps", type=_positive_int, default=None,
                        help=f"env steps of the normal phase (the whole run for the normal condition; default {DEFAULTS['steps']})")
    parser.add_argument("--fault-steps", type=_positive_int, default=None,
                        help="env steps under the fault after the normal phase (default: --steps)")
    parser.add_argument("--eval-every", type=_positive_int, default=None,
                        help=f"env steps between evaluations, a multiple of 50 (default {DEFAULTS['eval_every']})")
    parser.add_argument("--eval-episodes", type=_positive_int, default=DEFAULT_EVAL_EPISODES,
                        help=f"episodes per evaluation (default {DEFAULT_EVAL_EPISODES})")
    parser.add_argument("--eval-seed", type=_non_negative_int, default=DEFAULT_EVAL_SEED,
                        help=f"evaluation episode i resets with this seed + i (default {DEFAULT_EVAL_SEED})")
    parser.add_argument("--flownets-config", type=Path, default=None,
                        help="YAML of WINFlowNetsConfig fields for the WINFlowNets methods (default: the core's defaults)")
    parser.add_argument("--set", dest="flownets_set", nargs="+", action="extend", type=_assignment, default=None,
                        metavar="FIELD=VALUE", help="override WINFlowNetsConfig fields, e.g. --set flow_batch_episodes=8")
    parser.add_argument("--reaction-from", type=Path, default=None, metavar="RESULTS_DIR",
                        help="sac_reaction: react at the fault-phase detections of the winflownets run of the same "
                        "condition and seed in RESULTS_DIR/runs/, with its adapt_steps and adapt_recent_fraction")
    parser.add_argument("--workers", type=_positive_int, default=os.cpu_count() or 1,
                        help="local worker processes, one run each (default: the number of cores)")
    parser.add_argument("--ray-address", default=None,
                        help="run each run as a Ray task on this cluster (host:port, ray://host:port or auto) instead")
    parser.add_argument("--checkpoint-interval", type=_non_negative_float, default=300.0,
                        help="seconds between a WINFlowNets run's resume checkpoints, taken at evaluations (default 300)")
    parser.add_argument("--tensorboard", action="store_true",
                        help="write each run's scalars (evaluation and training returns, losses, fault switch, "
                        "detections) to OUT/tensorboard/<run>/ as it goes: tensorboard --logdir OUT/tensorboard")
    parser.add_argument("--quick", action="store_true",
                        help="smoke-test preset: 1 seed, 2000 + 1000 steps, eval every 250, short warm-up/pretrain")
    _add_metric_options(parser)
    return parser


def report_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="benchmark report", description="Write DIR/report/ from DIR/runs/.")
    parser.add_argument("--out", required=True, type=Path, help="the sweep's output folder")
    parser.add_argument("--check", action="store_true",
                        help="redraw in a scratch copy and compare with DIR/report/report.md (exit 1 if they differ); "
                             "DIR is not changed")
    _add_metric_options(parser)
    return parser


def _settings(args: argparse.Namespace, parser: argparse.ArgumentParser) -> metrics.SampleEfficiencySettings:
    try:
        return metrics.SampleEfficiencySettings(args.se_window, args.se_rel_tol, args.se_abs_tol)
    except ValueError as error:
        parser.error(str(error))


def _resolve(args: argparse.Namespace) -> dict[str, Any]:
    """Options with --quick and the defaults filled in where not given."""
    preset = QUICK if args.quick else {}
    resolved = {}
    for name in ("methods", "conditions", "seeds", "steps", "fault_steps", "eval_every"):
        given = getattr(args, name)
        resolved[name] = given if given is not None else preset.get(name, DEFAULTS[name])
    resolved["flownets_set"] = {**preset.get("flownets_set", {}), **dict(args.flownets_set or [])}
    return resolved


def _log(line: str) -> None:
    print(line, flush=True)


def _flownets_base(args: argparse.Namespace, options: dict[str, Any], parser: argparse.ArgumentParser) -> WINFlowNetsConfig:
    """The WINFlowNetsConfig every WINFlowNets run starts from (its variant and seed are set per run)."""
    if (args.flownets_set or args.flownets_config) and not any(m in FLOWNET_METHODS for m in options["methods"]):
        parser.error("--set and --flownets-config configure WINFlowNets methods, and none is selected")
    try:
        base = WINFlowNetsConfig.from_yaml(args.flownets_config) if args.flownets_config else WINFlowNetsConfig()
        for reserved in ("variant", "seed"):
            if reserved in options["flownets_set"]:
                raise ValueError(f"{reserved} is set per run by --methods/--seeds, not by --set")
        return base.replace(**options["flownets_set"])
    except ValueError as error:
        parser.error(f"WINFlowNets config: {error}")


def replayed_reaction(results_dir: Path, condition: str, seed: int, normal_steps: int, fault_steps: int) -> ReplayReaction:
    """The reaction of results_dir's winflownets run of this condition and seed, for a sac_reaction run.

    Only its fault-phase detections are replayed: a false alarm before the switch would make the
    normal phase differ from plain SAC's. Raises ValueError if the run is missing, was not reacting,
    or has another budget.
    """
    source = f"winflownets__{condition}__s{seed}"
    path = results_dir / "runs" / f"{source}.json"
    try:
        run = json.loads(path.read_text(encoding="utf-8"))
        spec, config = run["spec"], run["spec"]["flownets_config"]
        detections = run["detections"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise ValueError(f"--reaction-from: cannot read the detections of {path}: {error}") from None
    if (spec.get("normal_steps"), spec.get("fault_steps")) != (normal_steps, fault_steps):
        raise ValueError(f"--reaction-from: {path} ran {spec.get('normal_steps')} + {spec.get('fault_steps')} steps, "
                         f"this sweep {normal_steps} + {fault_steps}")
    if not config.get("reaction", False):
        raise ValueError(f"--reaction-from: {path} did not react to its detections (reaction: false)")
    return ReplayReaction.from_detections([d for d in detections if d["env_step"] >= normal_steps], config, source)


def _plan(
    args: argparse.Namespace, options: dict[str, Any], base: WINFlowNetsConfig, parser: argparse.ArgumentParser
) -> list[RunSpec]:
    """One RunSpec per condition x method x seed; a budget that does not fit is refused here."""
    fault_steps = options["fault_steps"] if options["fault_steps"] is not None else options["steps"]
    reacting = "sac_reaction" in options["methods"]
    if reacting != (args.reaction_from is not None):
        parser.error("sac_reaction needs --reaction-from RESULTS_DIR, and --reaction-from is for sac_reaction only")
    if reacting and "normal" in options["conditions"]:
        parser.error("sac_reaction reacts to a fault: give fault --conditions only")
    try:
        return [
            RunSpec(
                method=method,
                condition=condition,
                seed=seed,
                normal_steps=options["steps"],
                fault_steps=0 if condition == "normal" else fault_steps,
                eval_every=options["eval_every"],
                eval_episodes=args.eval_episodes,
                eval_seed=args.eval_seed,
                flownets_config=flownets_spec_config(base, method, seed) if method in FLOWNET_METHODS else None,
                reaction=(replayed_reaction(args.reaction_from, condition, seed, options["steps"], fault_steps)
                          if method == "sac_reaction" else None),
            )
            for condition in options["conditions"]
            for method in options["methods"]
            for seed in options["seeds"]
        ]
    except ValueError as error:
        parser.error(re.sub(r"\b(normal_steps|fault_steps|eval_every)\b", lambda m: _SPEC_OPTIONS[m.group(1)], str(error)))


def run_main(argv: Sequence[str]) -> int:
    parser = sweep_parser()
    args = parser.parse_args(argv)
    settings = _settings(args, parser)
    options = _resolve(args)
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a folder")
    if len(set(options["seeds"])) != len(options["seeds"]):
        parser.error(f"--seeds lists a seed twice: {options['seeds']}")
    for name in ("methods", "conditions"):
        if len(set(options[name])) != len(options[name]):
            parser.error(f"--{name} lists one twice: {options[name]}")
    if args.ray_address is not None:
        try:
            validate_ray_address(args.ray_address)
        except ValueError as error:
            parser.error(str(error))
    if args.flownets_config is not None and not args.flownets_config.is_file():
        parser.error(f"--flownets-config {args.flownets_config} is not a file")
    specs = _plan(args, options, _flownets_base(args, options, parser), parser)
    store = ResultStore(args.out)
    try:
        outcome = run_sweep(specs, store, args.workers, args.ray_address, args.checkpoint_interval, settings, _log,
                            tensorboard=args.tensorboard)
    except SweepError as error:
        print(f"benchmark: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    if outcome.completed or outcome.skipped:
        write_report(args.out, settings, _log)
    if outcome.failed:
        print(f"benchmark: {len(outcome.failed)} run(s) failed: {', '.join(outcome.failed)}", file=sys.stderr)
        return 1
    return 0


def report_main(argv: Sequence[str]) -> int:
    parser = report_parser()
    args = parser.parse_args(argv)
    settings = _settings(args, parser)
    try:
        if not args.check:
            write_report(args.out, settings, _log)
            return 0
        difference = check_report(args.out, settings, _log)
    except ReportError as error:
        print(f"benchmark report: error: {error}", file=sys.stderr)
        return 2
    if difference:
        print("\n".join(difference))
        print(f"benchmark report: {args.out}/report/report.md differs from what its runs/ give", file=sys.stderr)
        return 1
    print(f"[report] {args.out}/report/report.md is what its runs/ give")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `benchmark` executable."""
    arguments = list(sys.argv[1:] if argv is None else argv)
    if arguments[:1] == ["report"]:
        return report_main(arguments[1:])
    return run_main(arguments)


if __name__ == "__main__":
    sys.exit(main())
