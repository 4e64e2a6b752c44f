"""Env steps and wall time until benchmark runs reach a return level and stay there.

    .venv/bin/python bench/time_to_level.py RUN.csv [RUN.csv ...] [--level X] [--window 5]

Each RUN.csv is a benchmark run's evaluation CSV (RESULTS_DIR/runs/<run>.csv). A run reaches the
level at the first evaluation from which every mean of `window` consecutive evaluations is at or
above it (analysis.metrics.steps_to_recover: touching the level once and falling back does not
count). The default level is the best one every given run reaches: the lowest of their last window
means. Wall times are the runs' own clocks (wall_time_s, from the start of the run, evaluations
included), so they compare only between runs that shared the machine the same way (started side by
side in one sweep, or in two sweeps started together).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from winflow_ros.analysis.metrics import moving_average, steps_to_recover  # noqa: E402
from winflow_ros.benchmark.results import records_from_csv  # noqa: E402


def time_to_level(records: list[dict], level: float, window: int) -> tuple[int, float] | None:
    """(env step, wall s) at which the run reaches `level` and stays (None: it does not)."""
    means = [record["eval_mean"] for record in records]
    index = steps_to_recover(list(range(len(means))), means, level, window)
    return None if index is None else (records[index]["step"], records[index]["wall_time_s"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csvs", nargs="+", type=Path)
    parser.add_argument("--level", type=float, default=None, help="default: the best level every run reaches")
    parser.add_argument("--window", type=int, default=5, help="evaluations per window mean (default 5)")
    args = parser.parse_args()
    runs = {path.stem: records_from_csv(path.read_text()) for path in args.csvs}
    finals = {name: float(moving_average(np.array([r["eval_mean"] for r in records]), args.window)[-1])
              for name, records in runs.items()}
    level = min(finals.values()) if args.level is None else args.level
    print(f"level {level:.2f} ({'given' if args.level is not None else 'the lowest last window mean'}); "
          f"windows of {args.window} evaluations")
    for name, records in runs.items():
        reached = time_to_level(records, level, args.window)
        where = "not reached" if reached is None else f"from env step {reached[0]:7d}, {reached[1] / 60:6.1f} min"
        print(f"  {name:40s} last window {finals[name]:6.2f}; {where}")


if __name__ == "__main__":
    main()
