"""Where a sweep keeps its files, how they are written (atomically) and how they are read back.

Layout under the output folder:

    runs/<run_id>.csv          one row per evaluation (EVAL_COLUMNS)
    runs/<run_id>.json         summary: spec, metrics, timing; written last, so its presence marks
                               a completed run
    checkpoints/<run_id>/      resume state of a run in progress (removed when the run completes)
    tensorboard/<run_id>/      TensorBoard scalars of the run (with --tensorboard; control.telemetry.RunBoard)
    report/                    tables and plots (benchmark report)

A run counts as complete only if its JSON parses, has this schema, names the same spec as asked
for, and its CSV has as many rows as the JSON says; anything else is redone.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import shutil
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from winflow_common.atomic_file import atomic_write_bytes, fsync_dir
from winflow_ros.analysis import metrics

RUN_SCHEMA = "winflow_ros.benchmark.run/1"
EVAL_COLUMNS = (
    "step", "phase", "phase_step", "eval_mean", "eval_std", "ci_width", "episodes", "buffer_size", "wall_time_s",
)
_INT_COLUMNS = {"step", "phase_step", "episodes"}
_FLOAT_COLUMNS = {"eval_mean", "eval_std", "ci_width", "wall_time_s"}


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def commit_file(tmp_path: Path, path: Path) -> None:
    """fsync a file another library wrote under a temporary name, then move it into place."""
    with open(tmp_path, "rb") as stream:
        os.fsync(stream.fileno())
    os.replace(tmp_path, path)
    fsync_dir(path.parent)


def records_to_csv(records: Iterable[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=EVAL_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for record in records:
        writer.writerow({column: _csv_value(record[column]) for column in EVAL_COLUMNS})
    return buffer.getvalue()


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(float(value))  # round-trips exactly (float(): a numpy scalar's repr is np.float64(...))
    return value


def records_from_csv(text: str) -> list[dict[str, Any]]:
    """Parse an evaluation CSV; ValueError if a column is missing or a value does not parse."""
    reader = csv.DictReader(io.StringIO(text))
    if reader.fieldnames is None or tuple(reader.fieldnames) != EVAL_COLUMNS:
        raise ValueError(f"CSV header is {reader.fieldnames}, expected {list(EVAL_COLUMNS)}")
    records = []
    for line, row in enumerate(reader, start=2):
        try:
            record: dict[str, Any] = {}
            for column in EVAL_COLUMNS:
                value = row[column]
                if value is None:
                    raise ValueError(f"column {column} is missing")
                if column in _INT_COLUMNS:
                    record[column] = int(value)
                elif column in _FLOAT_COLUMNS:
                    record[column] = float(value)
                elif column == "buffer_size":
                    record[column] = int(value) if value != "" else None
                else:
                    record[column] = value
        except (TypeError, ValueError) as error:
            raise ValueError(f"CSV line {line}: {error}") from None
        records.append(record)
    return records


def phase_records(records: list[dict[str, Any]], phase: str) -> list[dict[str, Any]]:
    """One phase's records, in order."""
    return [record for record in records if record["phase"] == phase]


def phase_curve(records: list[dict[str, Any]], phase: str) -> tuple[list[int], list[float]]:
    """(phase_step, eval_mean) of one phase's records, in order."""
    chosen = phase_records(records, phase)
    return [record["phase_step"] for record in chosen], [record["eval_mean"] for record in chosen]


def build_summary(result: dict[str, Any], settings: metrics.SampleEfficiencySettings) -> dict[str, Any]:
    """The JSON summary of a finished run: its raw result (less the records) plus the metrics.

    `metrics` describe the measured phase (normal for the normal condition, else the fault phase,
    on steps since the switch); fault runs also get `normal_phase_metrics`.
    """
    spec = result["spec"]
    records = result["records"]
    measured = result["measured_phase"]
    summary = {
        "schema": RUN_SCHEMA,
        "run_id": result["run_id"],
        "method": spec["method"],
        "condition": spec["condition"],
        "seed": spec["seed"],
        "spec": spec,
        "method_config": result["method_config"],
        "measured_phase": measured,
        "metrics": metrics.curve_metrics(*phase_curve(records, measured), settings),
        "sample_efficiency_settings": dataclasses.asdict(settings),
        "evaluations": len(records),
        "env_steps": result["env_steps"],
        "counters": result["counters"],
        # The flow methods' fault monitor records (env_step: the run's env step); null for methods without one.
        "detections": result.get("detections"),
        # [env step, G's error] per tested episode, what the detector saw (bench/bench_detector.py replays it).
        "detector_signal": result.get("detector_signal"),
        "timing": result["timing"],
        "versions": result["versions"],
    }
    if measured == "fault":
        summary["normal_phase_metrics"] = metrics.curve_metrics(*phase_curve(records, "normal"), settings)
    return summary


@dataclass(frozen=True)
class StoredRun:
    """A completed run read back from disk."""

    summary: dict[str, Any]
    records: list[dict[str, Any]]


class ResultStore:
    """The files of one sweep output folder."""

    def __init__(self, out_dir: str | Path) -> None:
        # Absolute, since Ray workers write checkpoints here from another working directory.
        self.out_dir = Path(out_dir).resolve()
        self.runs_dir = self.out_dir / "runs"
        self.checkpoints_dir = self.out_dir / "checkpoints"
        self.report_dir = self.out_dir / "report"

    def csv_path(self, run_id: str) -> Path:
        return self.runs_dir / f"{run_id}.csv"

    def json_path(self, run_id: str) -> Path:
        return self.runs_dir / f"{run_id}.json"

    def checkpoint_dir(self, run_id: str) -> Path:
        return self.checkpoints_dir / run_id

    @property
    def tensorboard_root(self) -> Path:
        return self.out_dir / "tensorboard"

    def tensorboard_dir(self, run_id: str) -> Path:
        return self.tensorboard_root / run_id

    def write_run(self, summary: dict[str, Any], records: list[dict[str, Any]]) -> None:
        """CSV first, JSON last: a crash in between leaves no JSON, so the run is redone."""
        run_id = summary["run_id"]
        atomic_write_text(self.csv_path(run_id), records_to_csv(records))
        atomic_write_text(self.json_path(run_id), json.dumps(summary, indent=2, sort_keys=True) + "\n")
        shutil.rmtree(self.checkpoint_dir(run_id), ignore_errors=True)

    def read_run(self, run_id: str) -> StoredRun:
        """The run's summary and records; ValueError saying why if they are missing or inconsistent."""
        json_path = self.json_path(run_id)
        if not json_path.is_file():
            raise ValueError(f"{json_path} does not exist")
        try:
            summary = json.loads(json_path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise ValueError(f"{json_path} is not valid JSON: {error}") from None
        if not isinstance(summary, dict) or summary.get("schema") != RUN_SCHEMA:
            raise ValueError(f"{json_path} is not a {RUN_SCHEMA} summary")
        if summary.get("run_id") != run_id:
            raise ValueError(f"{json_path} holds run {summary.get('run_id')!r}, not {run_id!r}")
        csv_path = self.csv_path(run_id)
        if not csv_path.is_file():
            raise ValueError(f"{csv_path} does not exist")
        try:
            records = records_from_csv(csv_path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, ValueError) as error:
            raise ValueError(f"{csv_path}: {error}") from None
        if len(records) != summary.get("evaluations"):
            raise ValueError(f"{csv_path} has {len(records)} rows, the summary says {summary.get('evaluations')}")
        return StoredRun(summary=summary, records=records)

    def completed_run_ids(self) -> list[str]:
        """Run ids with a summary file (not yet validated), sorted."""
        if not self.runs_dir.is_dir():
            return []
        return sorted(path.stem for path in self.runs_dir.glob("*.json"))
