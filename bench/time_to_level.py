"""Env steps and wall time until benchmark runs reach a return level and stay there.

    .venv/bin/python bench/time_to_level.py RUN.csv [RUN.csv ...] [--level X] [--window 5] [--last 20]

Each RUN.csv is a benchmark run's evaluation CSV (RESULTS_DIR/runs/<run>.csv). A run reaches the
level at the first evaluation from which every mean of `window` consecutive evaluations is at or
above it (analysis.metrics.level_reached_at: touching the level once and falling back does not
count). The default level is the best one every given run reaches: the lowest of their last window
means. Wall times are the runs' own clocks (wall_time_s, from the start of the run, evaluations
included), so they compare only between runs that shared the machine the same way (started side by
side in one sweep, or in two sweeps started together).

Then each results folder's method (RESULTS_DIR/method, from the CSV's path and name) with its final
performance per seed (the mean of the seed's last 20 evaluations, as the report's tables, or of the last
--last: a 20k run evaluated every 1000 steps has the warm-up among its last 20), and its
difference from the first one given, paired by seed with a 95 % bootstrap interval: how two sweeps
with different --set changes compare (a sweep's own report pairs its methods with SAC).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from winflow_ros.analysis.metrics import (  # noqa: E402
    FINAL_EVALUATIONS,
    final_performance,
    level_reached_at,
    moving_average,
    paired_difference,
)
from winflow_ros.benchmark.results import records_from_csv  # noqa: E402


def time_to_level(records: list[dict], level: float, window: int) -> tuple[int, float] | None:
    """(env step, wall s) at which the run reaches `level` and stays (None: it does not)."""
    index = level_reached_at([record["eval_mean"] for record in records], level, window)
    return None if index is None else (records[index]["step"], records[index]["wall_time_s"])


def print_paired_finals(runs: dict[str, list[dict]], last: int = FINAL_EVALUATIONS) -> None:
    """Final performance (the mean of the last `last` evaluations) per seed of each RESULTS_DIR/method, and each
    minus the first, paired by seed."""
    groups: dict[str, dict[int, float]] = {}
    for name, records in runs.items():
        method, _, seed = name.rpartition("__s")
        means = [record["eval_mean"] for record in records if record["step"] > 0]
        groups.setdefault(method, {})[int(seed)] = final_performance(means, last).mean
    print(f"final performance (mean of the last {last} evaluations) per seed")
    for method, finals in groups.items():
        print(f"  {method:48s} " + ", ".join(f"s{seed} {value:6.2f}" for seed, value in sorted(finals.items())))
    first, *others = groups
    for method in others:
        difference = paired_difference(groups[method], groups[first])
        if difference is None or difference.interval is None:
            continue
        print(f"  {method} - {first}: {difference} paired over seeds {list(difference.seeds)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csvs", nargs="+", type=Path)
    parser.add_argument("--level", type=float, default=None, help="default: the best level every run reaches")
    parser.add_argument("--window", type=int, default=5, help="evaluations per window mean (default 5)")
    parser.add_argument("--last", type=int, default=FINAL_EVALUATIONS,
                        help=f"evaluations per final performance (default {FINAL_EVALUATIONS}, the report's)")
    args = parser.parse_args()
    # Named RESULTS_DIR/run: two sweeps' runs of one method and seed have the same file name.
    runs = {f"{path.parent.parent.name}/{path.stem}": records_from_csv(path.read_text()) for path in args.csvs}
    finals = {name: float(moving_average(np.array([r["eval_mean"] for r in records]), args.window)[-1])
              for name, records in runs.items()}
    level = min(finals.values()) if args.level is None else args.level
    print(f"level {level:.2f} ({'given' if args.level is not None else 'the lowest last window mean'}); "
          f"windows of {args.window} evaluations")
    for name, records in runs.items():
        reached = time_to_level(records, level, args.window)
        where = "not reached" if reached is None else f"from env step {reached[0]:7d}, {reached[1] / 60:6.1f} min"
        print(f"  {name:48s} last window {finals[name]:6.2f}; {where}")
    print_paired_finals(runs, args.last)


if __name__ == "__main__":
    main()
