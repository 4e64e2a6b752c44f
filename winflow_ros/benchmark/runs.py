"""Executing benchmark runs: evaluation every eval_every env steps, progress lines, resumable checkpoints.

Resuming from a run's own checkpoint gives the same records as running straight through (see
learners.py for why). Shared normal phase: fault runs of one method and seed with the same normal
phase (same spec but for condition and fault_steps) train identically until the switch, so
execute_chain trains it once. The first run of a chain writes its learner at the end of the normal
phase, before the switch, into each later run's checkpoint folder as that run's own checkpoint;
each later run resumes from it, so its records are those it would give alone (tested), for a
quarter to a third less compute.
"""
from __future__ import annotations

import dataclasses
import json
import pickle
import platform
import shutil
import sys
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import mujoco
import numpy as np
import stable_baselines3
import torch

from winflow_ros.analysis import metrics
from winflow_ros.benchmark.learners import Learner, learner_class
from winflow_ros.benchmark.results import atomic_write_text
from winflow_ros.benchmark.spec import Phase, RunSpec
from winflow_ros.control.telemetry import RunBoard
from winflow_ros.flownets import CheckpointError, trainer
from winflow_ros.env.gym_env import make_env

_CHECKPOINT_SCHEMA = "winflow_ros.benchmark.checkpoint/1"


@dataclass
class _Timing:
    """Seconds spent, accumulated over every session of the run."""

    wall_s: float = 0.0
    eval_s: float = 0.0
    checkpoint_s: float = 0.0
    sessions: int = 0


class _Run:
    """Executes one RunSpec, evaluating, reporting progress and checkpointing as it goes."""

    def __init__(
        self,
        spec: RunSpec,
        checkpoint_dir: Path | None,
        checkpoint_interval_s: float,
        progress: Callable[[str], None],
        normal_phase_to: Sequence[tuple[RunSpec, Path]] = (),
        tensorboard_dir: Path | None = None,
    ) -> None:
        self.spec = spec
        self.normal_phase_to = list(normal_phase_to)
        self.normal_phase_from: str | None = None
        self.checkpoint_dir = checkpoint_dir
        self.checkpoint_interval_s = checkpoint_interval_s
        self.progress = progress
        self.train_env = make_env(seed=spec.seed)
        self.eval_env = make_env()
        self.records: list[dict[str, Any]] = []
        self.timing = _Timing()
        self.resumed_from_step: int | None = None
        self._session_start = time.perf_counter()
        self._session_start_steps = 0
        self._last_checkpoint = time.perf_counter()
        self._phase: Phase | None = None
        self.learner: Learner = self._restore_or_create()
        self.timing.sessions += 1
        self.board: RunBoard | None = None
        self._detections_written = 0
        if tensorboard_dir is not None:
            self._open_board(tensorboard_dir)

    # ------------------------------------------------------------ checkpoints
    def _restore_or_create(self) -> Learner:
        kind = learner_class(self.spec.method)
        state = self._read_checkpoint_state()
        if state is not None:
            try:
                timing = _Timing(**state["timing"])
                records = list(state["records"])
                learner = kind.restore(self.spec, self.train_env, self.checkpoint_dir, state["files"])
                if learner.env_steps != state["env_steps"]:
                    raise CheckpointError(f"checkpoint is at step {learner.env_steps}, its state says {state['env_steps']}")
            except (
                CheckpointError, OSError, ValueError, KeyError, IndexError, TypeError, EOFError, zipfile.BadZipFile,
                pickle.UnpicklingError,
            ) as error:
                self.progress(f"[{self.spec.run_id}] cannot resume ({type(error).__name__}: {error}); starting over")
            else:
                self.records = records
                self.timing = timing
                self.resumed_from_step = learner.env_steps
                self._session_start_steps = learner.env_steps
                self.normal_phase_from = state.get("normal_phase_from")
                source = f"the normal phase of {self.normal_phase_from}" if self.normal_phase_from else "its checkpoint"
                self.progress(f"[{self.spec.run_id}] resuming from {source} at step {learner.env_steps}")
                return learner
        if self.checkpoint_dir is not None:
            shutil.rmtree(self.checkpoint_dir, ignore_errors=True)
        return kind(self.spec, self.train_env)

    def _read_checkpoint_state(self) -> dict[str, Any] | None:
        if self.checkpoint_dir is None:
            return None
        path = self.checkpoint_dir / "state.json"
        if not path.is_file():
            return None
        try:
            state = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            self.progress(f"[{self.spec.run_id}] ignoring unreadable checkpoint state {path}: {error}")
            return None
        if not isinstance(state, dict) or state.get("schema") != _CHECKPOINT_SCHEMA or not self.spec.matches(state.get("spec")):
            self.progress(f"[{self.spec.run_id}] ignoring checkpoint {path}: made for another spec")
            return None
        return state

    def _checkpoint(self) -> None:
        """Save the learner, then commit records and file names with one atomic state.json write."""
        if self.checkpoint_dir is None:
            return
        started = time.perf_counter()
        self._write_checkpoint(self.checkpoint_dir, self.spec, self.records)
        self.timing.checkpoint_s += time.perf_counter() - started
        self._last_checkpoint = time.perf_counter()

    def _write_checkpoint(self, directory: Path, spec: RunSpec, records: list[dict[str, Any]]) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        files = self.learner.save(directory, str(self.learner.env_steps))
        state = {
            "schema": _CHECKPOINT_SCHEMA,
            "spec": spec.to_dict(),
            "env_steps": self.learner.env_steps,
            "files": files,
            "records": records,
            "timing": dataclasses.asdict(self._timing_now()),
            "normal_phase_from": self.normal_phase_from if spec == self.spec else self.spec.run_id,
        }
        atomic_write_text(directory / "state.json", json.dumps(state))
        for stale in directory.iterdir():
            if stale.name != "state.json" and stale.name not in files:
                stale.unlink()

    def _hand_on_normal_phase(self) -> None:
        """Give the learner at the end of the normal phase to the chain's later runs, as their checkpoint.

        A run whose folder already holds a checkpoint of its own keeps it (it has progress to resume).
        """
        normal_records = [record for record in self.records if record["phase"] == "normal"]
        for spec, directory in self.normal_phase_to:
            if spec.normal_phase_key != self.spec.normal_phase_key:
                raise ValueError(f"{spec.run_id} has another normal phase than {self.spec.run_id}")
            if not (directory / "state.json").exists():
                self._write_checkpoint(directory, spec, normal_records)

    # ------------------------------------------------------------ TensorBoard
    def _open_board(self, directory: Path) -> None:
        """A fresh run starts an empty log; a resumed one purges what was written after its checkpoint,
        or, where its log is missing (a run handed its normal phase by another), writes what it inherited."""
        step = self.learner.env_steps
        if self.resumed_from_step is None:
            shutil.rmtree(directory, ignore_errors=True)
            self.board = RunBoard(directory)
            return
        inherited = not RunBoard.has_events(directory)
        self.board = RunBoard(directory, purge_step=None if inherited else step + 1)
        if not inherited:
            self._detections_written = len(self.learner.detections() or [])
            return
        for phase in self.spec.phases():  # a switch at this very step is written by execute() unless evaluated
            evaluated = any(r["phase"] == phase.name and r["phase_step"] == 0 for r in self.records)
            if phase.start < step or (phase.start == step and evaluated):
                self.board.fault(phase.start, phase.fault)
        for record in self.records:
            self.board.evaluation(record)
        self._write_detections()
        if self.normal_phase_from:
            self.board.note(f"normal phase trained by {self.normal_phase_from}: its training scalars are in "
                            f"that run's folder", step)

    def _write_detections(self) -> None:
        detections = self.learner.detections() or []
        for record in detections[self._detections_written:]:
            self.board.detection(record)
        self._detections_written = len(detections)

    def _on_episode(self, env_step: int, episode_return: float, values: dict[str, float | None]) -> None:
        self.board.episode(env_step, episode_return, values)

    # ------------------------------------------------------------ evaluation
    def _timing_now(self) -> _Timing:
        """Accumulated timing including the current session so far."""
        now = time.perf_counter()
        return dataclasses.replace(self.timing, wall_s=self.timing.wall_s + now - self._session_start)

    def _evaluate(self, step: int) -> None:
        """Evaluate the policy as it stands after `step` env steps and record the point."""
        phase = self._phase
        started = time.perf_counter()
        mean, std = trainer.evaluate(
            self.eval_env, self.learner.policy, episodes=self.spec.eval_episodes, seed=self.spec.eval_seed
        )
        self.timing.eval_s += time.perf_counter() - started
        record = {
            "step": step,
            "phase": phase.name,
            "phase_step": step - phase.start,
            "eval_mean": mean,
            "eval_std": std,
            "ci_width": metrics.ci_width(std, self.spec.eval_episodes),
            "episodes": self.spec.eval_episodes,
            "buffer_size": self.learner.buffer_size,
            "wall_time_s": self._timing_now().wall_s,
        }
        self.records.append(record)
        if self.board is not None:
            self.board.evaluation(record)
            self._write_detections()
            self.board.flush()  # what a killed worker loses: the episodes since the last evaluation
        self._report_progress(record)

    def _report_progress(self, record: dict[str, Any]) -> None:
        elapsed = time.perf_counter() - self._session_start
        steps_done = record["step"] - self._session_start_steps
        rate = steps_done / elapsed if elapsed > 0 and steps_done > 0 else float("nan")
        remaining = self.spec.total_steps - record["step"]
        eta = _format_seconds(remaining / rate) if rate == rate and rate > 0 else "?"
        phase = self._phase
        self.progress(
            f"[{self.spec.run_id}] {record['phase']} {record['phase_step']}/{phase.end - phase.start}"
            f" (run step {record['step']}/{self.spec.total_steps})"
            f" return {record['eval_mean']:.2f} ± {record['eval_std']:.2f}"
            f" | {rate:.0f} steps/s | ETA {eta}"
        )

    def _on_boundary(self, step: int) -> None:
        self._evaluate(step)
        due = time.perf_counter() - self._last_checkpoint >= self.checkpoint_interval_s
        if self.learner.checkpoints_mid_phase and due and self.learner.env_steps < self._phase.end:
            self._checkpoint()

    # ------------------------------------------------------------ the run
    def execute(self) -> dict[str, Any]:
        for phase in self.spec.phases():
            if self.learner.env_steps >= phase.end:
                continue
            self._phase = phase
            evaluated_start = any(r["phase"] == phase.name and r["phase_step"] == 0 for r in self.records)
            if phase.name == "fault" and self.learner.env_steps == phase.start and not evaluated_start:
                self._hand_on_normal_phase()  # before the switch and its evaluation change anything
            self.learner.set_fault(phase.fault)
            self.eval_env.set_fault(phase.fault)
            if self.learner.env_steps == phase.start and not evaluated_start:
                if self.board is not None:
                    self.board.fault(phase.start, phase.fault)
                self._evaluate(phase.start)
                if phase.start > 0:
                    self._checkpoint()  # the fault switch: a clean boundary for every learner
            self.learner.train(phase, self.spec.eval_every, self._on_boundary,
                               None if self.board is None else self._on_episode)
        if self.board is not None:
            self._write_detections()
            self.board.close()
        timing = self._timing_now()
        train_s = max(timing.wall_s - timing.eval_s - timing.checkpoint_s, 1e-9)
        return {
            "run_id": self.spec.run_id,
            "spec": self.spec.to_dict(),
            "measured_phase": self.spec.measured_phase,
            "records": self.records,
            "method_config": self.learner.method_config(),
            "env_steps": self.learner.env_steps,
            "counters": self.learner.extra_counters(),
            "detections": self.learner.detections(),
            "detector_signal": self.learner.detector_signal(),
            "timing": {
                **dataclasses.asdict(timing),
                "train_s": train_s,
                "env_steps_per_s": self.learner.env_steps / train_s,
                "resumed_from_step": self.resumed_from_step,
                "normal_phase_from": self.normal_phase_from,
            },
            "versions": software_versions(),
        }


def software_versions() -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "gymnasium": gymnasium.__version__,
        "mujoco": mujoco.__version__,
        "stable_baselines3": stable_baselines3.__version__,
    }


def _format_seconds(seconds: float) -> str:
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"


def execute_run(
    spec_dict: dict[str, Any],
    checkpoint_dir: str | None,
    checkpoint_interval_s: float = 300.0,
    progress: Callable[[str], None] | None = None,
    tensorboard_dir: str | None = None,
) -> dict[str, Any]:
    """Run (or resume) one spec in this process with one torch thread; returns its raw result.

    The result holds the spec, the evaluation records, the method's hyperparameters and timing;
    the sweep adds the metrics and writes the files. Progress lines go to `progress` (default: stdout).
    With tensorboard_dir, the run's scalars are written there as it goes (control.telemetry.RunBoard).
    """
    (result,) = execute_chain([spec_dict], [checkpoint_dir], checkpoint_interval_s, progress, [tensorboard_dir])
    return result


def execute_chain(
    spec_dicts: Sequence[dict[str, Any]],
    checkpoint_dirs: Sequence[str | None],
    checkpoint_interval_s: float = 300.0,
    progress: Callable[[str], None] | None = None,
    tensorboard_dirs: Sequence[str | None] | None = None,
) -> list[dict[str, Any]]:
    """Run specs one after another in this process; later runs start from an earlier one's normal phase.

    Every spec must have the same normal_phase_key. Each finished run's result is also kept in its
    checkpoint folder (result.json), so a chain that is stopped and started again skips it.
    """
    torch.set_num_threads(1)
    specs = [RunSpec.from_dict(values) for values in spec_dicts]
    if len({spec.normal_phase_key for spec in specs}) > 1:
        raise ValueError("a chain's runs must share their normal phase: " + ", ".join(spec.run_id for spec in specs))
    directories = [None if directory is None else Path(directory) for directory in checkpoint_dirs]
    boards = [None if board is None else Path(board) for board in (tensorboard_dirs or [None] * len(specs))]
    report = progress or _print_line
    results = []
    for index, (spec, directory, board) in enumerate(zip(specs, directories, boards, strict=True)):
        result = _finished_result(spec, directory)
        if result is None:
            later = [(s, d) for s, d in zip(specs[index + 1:], directories[index + 1:]) if d is not None]
            result = _Run(spec, directory, checkpoint_interval_s, report, later, board).execute()
            if directory is not None:
                atomic_write_text(directory / "result.json", json.dumps(result))
        results.append(result)
    return results


def _print_line(line: str) -> None:
    """A worker's progress line; on a terminal it first erases the sweep's progress bar (redrawn below it)."""
    print(("\r\033[K" if sys.stdout.isatty() else "") + line, flush=True)


def _finished_result(spec: RunSpec, directory: Path | None) -> dict[str, Any] | None:
    """The result a stopped chain left in the run's folder, if it is for this spec."""
    path = None if directory is None else directory / "result.json"
    if path is None or not path.is_file():
        return None
    try:
        result = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return result if isinstance(result, dict) and result.get("spec") == spec.to_dict() else None
