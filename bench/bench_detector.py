"""Replay the fault monitor's change test on recorded G-error series with other settings: false alarms and delays.

Run from the repository root:
  .venv/bin/python bench/bench_detector.py RESULTS_DIR_OR_RUN_JSON... [--threshold 8 10] [--drift 1.0]
      [--min-level 0 0.01 0.02]
  .venv/bin/python bench/bench_detector.py test/data/g_error_series.json

A benchmark run JSON of a flow method carries `detector_signal` ([env step, G's error] of every
dual-phase episode its fault monitor tested); a results directory is read as RESULTS_DIR/runs/*.json.
The committed probe series (test/data/g_error_series.json, columns env_step, fault, g_error) is read
too. For each setting it prints, over all series: the detections before a series' first fault switch
(false alarms) against the env steps tested there, and the delay from each series' first switch to
its first detection after it. The revert test needs G's frozen copy, which a series does not hold:
only the change test (a rising error) is replayed.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from winflow_ros.flownets.detector import DetectorSettings, replay_changes  # noqa: E402


@dataclass(frozen=True)
class Series:
    """One run's tested episodes and its first fault switch (None: the arm stayed intact)."""

    name: str
    points: list[tuple[int, float]]
    switch: int | None


def run_json_series(path: Path) -> list[Series]:
    run = json.loads(path.read_text("utf-8"))
    signal = run.get("detector_signal")
    if not signal:
        return []
    spec = run["spec"]
    switch = spec["normal_steps"] if spec.get("fault_steps") else None
    return [Series(run.get("run_id", path.stem), [(int(step), float(value)) for step, value in signal], switch)]


def probe_series(path: Path) -> list[Series]:
    """test/data/g_error_series.json: rows of (env_step, fault, g_error) per seed."""
    found = []
    for seed, entry in json.loads(path.read_text("utf-8"))["series"].items():
        rows = entry["rows"]
        # The switch is at the end of the episode before the first faulty one.
        switch = next((step - 50 for step, fault, _ in rows if fault != "none"), None)
        found.append(Series(f"{path.stem}:{seed}", [(step, error) for step, _, error in rows], switch))
    return found


def load(paths: list[str]) -> list[Series]:
    found: list[Series] = []
    for name in paths:
        path = Path(name)
        files = sorted((path / "runs").glob("*.json")) if path.is_dir() else [path]
        for file in files:
            data = json.loads(file.read_text("utf-8"))
            found += probe_series(file) if "series" in data else run_json_series(file)
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="+")
    parser.add_argument("--threshold", type=float, nargs="+", default=[DetectorSettings.threshold])
    parser.add_argument("--drift", type=float, nargs="+", default=[DetectorSettings.drift])
    parser.add_argument("--min-level", type=float, nargs="+", default=[0.0],
                        help="drop detections whose episode error is below this (replay_changes)")
    args = parser.parse_args()
    series = load(args.paths)
    if not series:
        raise SystemExit("no detector_signal in these files (runs written before it was recorded have none)")
    tested = sum(sum(1 for step, _ in s.points if s.switch is None or step <= s.switch) for s in series)
    print(f"{len(series)} series, {tested} episodes ({tested * 50} env steps) before a switch or without one")
    for threshold, drift, min_level in itertools.product(args.threshold, args.drift, args.min_level):
        settings = DetectorSettings(threshold=threshold, drift=drift)
        false_alarms: list[str] = []
        delays: list[str] = []
        for entry in series:
            detections = replay_changes(entry.points, settings, min_level)
            false_alarms += [f"{entry.name}@{d.env_step} ({d.level:.4f})" for d in detections
                             if entry.switch is None or d.env_step <= entry.switch]
            if entry.switch is not None:
                after = [d.env_step - entry.switch for d in detections if d.env_step > entry.switch]
                delays.append(f"{entry.name}: {after[0] if after else 'not found'}")
        print(f"h {threshold:g}, k {drift:g}, min_level {min_level:g}: {len(false_alarms)} false alarm(s)"
              + (f" [{', '.join(false_alarms)}]" if false_alarms else "")
              + (f"; delays after the switch: {', '.join(delays)}" if delays else ""))


if __name__ == "__main__":
    main()
