"""Prints the fault-protocol table of benchmark runs: per method and fault, seed means, and paired differences.

    .venv/bin/python bench/fault_protocol_table.py RESULTS_DIR [LABEL=RESULTS_DIR ...]

RESULTS_DIR is a benchmark --out folder (its runs/*.json and *.csv); several folders are read as one
set. A folder given as LABEL=RESULTS_DIR has its methods named "method (LABEL)", so two sweeps of one
method with different settings (e.g. the reaction on and off) are told apart. For each fault
condition and method: the normal-phase final performance (the benchmark's final-performance metric
over the evaluations before the switch; the header says how many), the return at the switch (the
carried-over policy on the broken arm), 10k steps after it, the fault-phase final performance, its
sample efficiency and the sampled training return at the end (flow methods), each as the mean over
seeds with the per-seed values.
Then every pair of methods, paired by seed: the mean difference of the fault-phase final
performance with a 95 % percentile-bootstrap interval over seeds.
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from winflow_ros.analysis import metrics  # noqa: E402
from winflow_ros.benchmark.spec import CONDITIONS  # noqa: E402

AFTER_SWITCH = 10_000  # env steps after the switch of the "10k after" column


def labelled_folder(text: str) -> tuple[str | None, Path]:
    """LABEL=RESULTS_DIR or RESULTS_DIR."""
    label, separator, folder = text.partition("=")
    return (label, Path(folder)) if separator else (None, Path(text))


def load_runs(folders: list[tuple[str | None, Path]]) -> list[dict]:
    runs = []
    for label, folder in folders:
        for path in sorted((folder / "runs").glob("*.json")):
            summary = json.loads(path.read_text())
            if label:
                summary["method"] = f"{summary['method']} ({label})"
            with open(path.with_suffix(".csv"), newline="") as stream:
                summary["rows"] = [{k: float(v) if k not in ("phase",) else v for k, v in row.items()}
                                   for row in csv.DictReader(stream)]
            runs.append(summary)
    return runs


def fault_value(run: dict, phase_step: int) -> float:
    (row,) = [r for r in run["rows"] if r["phase"] == "fault" and int(r["phase_step"]) == phase_step]
    return row["eval_mean"]


def cell(values: list[float | None]) -> str:
    present = [v for v in values if v is not None]
    if not present:
        return ""
    spread = f" ± {statistics.stdev(present):.2f}" if len(present) > 1 else ""
    return f"{statistics.fmean(present):.2f}{spread} ({', '.join(f'{v:.2f}' for v in present)})"


def evaluation_count(runs: list[dict], metrics_key: str) -> str:
    """How many evaluations the runs' final performance averages ("last N"; several counts: each)."""
    counts = sorted({run[metrics_key]["final_evaluations"] for run in runs})
    return "last " + "/".join(str(count) for count in counts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", type=labelled_folder, metavar="[LABEL=]RESULTS_DIR")
    runs = load_runs(parser.parse_args().folders)
    for condition in [c for c in CONDITIONS if c != "normal"]:
        members = [run for run in runs if run["condition"] == condition]
        if not members:
            continue
        methods = sorted({run["method"] for run in members})
        print(f"\n### {condition}\n")
        print(f"| method | seeds | normal phase, final ({evaluation_count(members, 'normal_phase_metrics')}) | at the switch"
              f" | 10k after | fault final ({evaluation_count(members, 'metrics')})"
              " | sample efficiency after the switch | sampled return at the end |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for method in methods:
            own = sorted((run for run in members if run["method"] == method), key=lambda run: run["seed"])
            efficiency = [run["metrics"]["sample_efficiency_steps"] for run in own]
            print(f"| {method} | {', '.join(str(run['seed']) for run in own)}"
                  f" | {cell([run['normal_phase_metrics']['final_mean'] for run in own])}"
                  f" | {cell([fault_value(run, 0) for run in own])}"
                  f" | {cell([fault_value(run, AFTER_SWITCH) for run in own])}"
                  f" | {cell([run['metrics']['final_mean'] for run in own])}"
                  f" | {', '.join('not stabilised' if e is None else str(e) for e in efficiency)}"
                  f" | {cell([run['counters'].get('sampled_return') for run in own])} |")
        print("\nPaired by seed, fault final performance (95 % bootstrap interval over seeds):\n")
        finals = {method: {run["seed"]: run["metrics"]["final_mean"] for run in members if run["method"] == method}
                  for method in methods}
        for first, second in itertools.combinations(methods, 2):
            difference = metrics.paired_difference(finals[first], finals[second])
            if difference is None or difference.interval is None:
                continue
            print(f"- {first} - {second}: {difference} over seeds {list(difference.seeds)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
