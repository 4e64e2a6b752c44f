"""Replay the fault monitor's change test on recorded G-error series with other settings: false alarms and delays.

Run from the repository root:
  .venv/bin/python bench/bench_detector.py RESULTS_DIR_OR_RUN_JSON... [--threshold 8 10] [--drift 1.0]
      [--min-spread 0.05 0.3] [--min-level 0 4] [--signal episode familiar local local_all local_sa] [--min-share 0 0.3]
  .venv/bin/python bench/bench_detector.py test/data/g_error_series.json

A benchmark run JSON of a flow method carries `detector_signal` ([env step, G's error, its error on
the episode's familiar transitions, their share, the local ratio on them and on every transition, the
share familiar by the arm's input (s, a) and the local ratio on those] of every dual-phase episode its fault monitor tested; adaptation.FaultMonitor.signals; older runs have
shorter rows); a results directory is read as RESULTS_DIR/runs/*.json. --signal picks the value the
test watches (the config's detector_signal: episode, familiar, local, local_all or local_sa); familiar,
local and local_sa skip episodes with fewer than --min-share of their transitions familiar, as the monitor does.
The committed probe series (test/data/g_error_series.json, columns env_step, fault, g_error) is read
too. For each setting it prints, over all series: the detections before a series' first fault switch
(false alarms) against the env steps tested there, and the delay from each series' first switch to
its first detection after it (the fault runs of one seed in one sweep share their normal phase,
whose false alarms count once). The revert test needs G's frozen copy, which a series does not hold:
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

from winflow_ros.flownets.adaptation import SHARE_TESTED, EpisodeSignals  # noqa: E402
from winflow_ros.flownets.config import DETECTOR_SIGNALS  # noqa: E402
from winflow_ros.flownets.detector import DetectorSettings, replay_changes  # noqa: E402


@dataclass(frozen=True)
class Series:
    """One run's tested episodes and its first fault switch (None: the arm stayed intact).

    rows: (env step, the signals the monitor recorded for that episode; None where a run did not record one).
    """

    name: str
    rows: list[tuple[int, EpisodeSignals]]
    switch: int | None
    normal_phase: str  # the runs of one sweep and seed share their normal phase: its false alarms count once

    def points(self, signal: str, min_share: float) -> list[tuple[int, float]]:
        """The (env step, value) series the change test sees for this signal (EpisodeSignals.tested, as the monitor)."""
        return [(step, value) for step, signals in self.rows if (value := signals.tested(signal, min_share)) is not None]


def run_json_series(path: Path) -> list[Series]:
    run = json.loads(path.read_text("utf-8"))
    signal = run.get("detector_signal")
    if not signal:
        return []
    spec = run["spec"]
    switch = spec["normal_steps"] if spec.get("fault_steps") else None
    rows = [EpisodeSignals.from_record(row) for row in signal]
    name = run.get("run_id", path.stem)
    normal_phase = f"{path.parent}/{spec['method']}__s{spec['seed']}" if switch is not None else f"{path.parent}/{name}"
    return [Series(name, rows, switch, normal_phase)]


def probe_series(path: Path) -> list[Series]:
    """test/data/g_error_series.json: rows of (env_step, fault, g_error) per seed (no familiar error)."""
    found = []
    for seed, entry in json.loads(path.read_text("utf-8"))["series"].items():
        rows = entry["rows"]
        # The switch is at the end of the episode before the first faulty one.
        switch = next((step - 50 for step, fault, _ in rows if fault != "none"), None)
        name = f"{path.stem}:{seed}"
        found.append(Series(name, [EpisodeSignals.from_record((step, error)) for step, _, error in rows], switch, name))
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
    parser.add_argument("--min-spread", type=float, nargs="+", default=[DetectorSettings.min_spread],
                        help="floor of the CUSUM's spread (the config's detector_min_spread)")
    parser.add_argument("--min-level", type=float, nargs="+", default=[0.0],
                        help="drop detections whose episode error is below this (replay_changes)")
    parser.add_argument("--signal", nargs="+", choices=DETECTOR_SIGNALS, default=["episode"],
                        help="what the test watches (the config's detector_signal)")
    parser.add_argument("--min-share", type=float, nargs="+", default=[0.0],
                        help="familiar, local, local_sa: skip episodes with a smaller share of familiar transitions")
    args = parser.parse_args()
    series = load(args.paths)
    if not series:
        raise SystemExit("no detector_signal in these files (runs written before it was recorded have none)")
    before: dict[str, int] = {}  # tested episodes before the switch, per normal phase
    for entry in series:
        before[entry.normal_phase] = sum(1 for step, *_ in entry.rows if entry.switch is None or step <= entry.switch)
    tested = sum(before.values())
    print(f"{len(series)} series, {len(before)} normal phases: {tested} episodes ({tested * 50} env steps) "
          "before a switch or without one")
    for signal, min_share, threshold, drift, min_spread, min_level in itertools.product(
            args.signal, args.min_share, args.threshold, args.drift, args.min_spread, args.min_level):
        if signal not in SHARE_TESTED and min_share != args.min_share[0]:
            continue  # the share does not change this signal
        settings = DetectorSettings(threshold=threshold, drift=drift, min_spread=min_spread)
        false_alarms: dict[tuple[str, int], str] = {}  # one per normal phase and env step
        delays: list[str] = []
        for entry in series:
            detections = replay_changes(entry.points(signal, min_share), settings, min_level)
            false_alarms.update({(entry.normal_phase, d.env_step): f"{entry.name}@{d.env_step} ({d.level:.4f})"
                                 for d in detections if entry.switch is None or d.env_step <= entry.switch})
            if entry.switch is not None:
                after = [d.env_step - entry.switch for d in detections if d.env_step > entry.switch]
                delays.append(f"{entry.name}: {after[0] if after else 'not found'}")
        label = f"{signal} (share >= {min_share:g})" if signal in SHARE_TESTED else signal
        print(f"{label}, h {threshold:g}, k {drift:g}, min_spread {min_spread:g}, min_level {min_level:g}: "
              f"{len(false_alarms)} false alarm(s)"
              + (f" [{', '.join(false_alarms.values())}]" if false_alarms else "")
              + (f"; delays after the switch: {', '.join(delays)}" if delays else ""))


if __name__ == "__main__":
    main()
