"""`benchmark --tensorboard` and the sweep's progress line: event files read back with TensorBoard's own reader.

Real training at tiny budgets: one `--quick`-sized sweep as a subprocess (one method, one seed, a fault
condition), and in-process runs for SB3's losses and for a chain's second run, which inherits its
normal phase.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from test_benchmark_runs import Interrupt, interrupting_progress, tiny_spec
from winflow_ros.benchmark.runs import execute_chain, execute_run
from winflow_ros.benchmark.sweep import sweep_line
from winflow_ros.control.telemetry import RunBoard, scalar_group

REPO = Path(__file__).resolve().parents[1]
RUN_ID = "winflownets__actuator_damage__s0"
SWEEP = [
    "--methods", "winflownets", "--conditions", "actuator_damage", "--seeds", "0", "--steps", "100",
    "--fault-steps", "50", "--eval-every", "50", "--eval-episodes", "2", "--workers", "1", "--tensorboard",
    "--set", "warmup_steps=50", "candidate_actions=64", "flow_actions=8", "flow_batch_episodes=2",
]


def scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar series of a log directory, as TensorBoard loads it (orphaned steps purged)."""
    events = EventAccumulator(str(log_dir))
    events.Reload()
    return {tag: [(event.step, event.value) for event in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def same_points(logged: list[tuple[int, float]], expected: list[tuple[int, float]]) -> bool:
    """Same steps, same values to float32 (TensorBoard's scalar type)."""
    return ([step for step, _ in logged] == [step for step, _ in expected]
            and [value for _, value in logged] == pytest.approx([value for _, value in expected], rel=1e-6))


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("tensorboard_sweep")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    completed = subprocess.run([sys.executable, "-m", "winflow_ros.benchmark", *SWEEP, "--out", str(out)],
                               cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    return out, completed


@pytest.mark.slow
def test_the_sweep_writes_one_log_per_run_with_its_evaluations_training_and_fault(sweep):
    out, completed = sweep
    assert [path.name for path in (out / "tensorboard").iterdir()] == [RUN_ID]
    series = scalars(out / "tensorboard" / RUN_ID)
    summary = json.loads((out / "runs" / f"{RUN_ID}.json").read_text())
    rows = (out / "runs" / f"{RUN_ID}.csv").read_text().splitlines()[1:]
    evaluations = [(int(row.split(",")[0]), float(row.split(",")[3])) for row in rows]
    assert same_points(series["evaluation/return"], evaluations)  # normal 0, 50, 100; fault 100, 150
    assert [step for step, _ in series["evaluation/return"]] == [0, 50, 100, 100, 150]
    assert series["fault/active"] == [(0, 0.0), (100, 1.0)]  # the switch at the end of the normal phase
    assert [step for step, _ in series["episode/return"]] == [50, 100, 150]  # one per 50-step training episode
    assert all(-200 < value < 0 for _, value in series["episode/return"])
    assert "loss/flow_loss" in series and "loss/retrieval_loss" in series
    detections = summary["detections"]  # the run JSON carries them (none this short)
    assert isinstance(detections, list)
    assert len(series.get("detection/event", [])) == len(detections)
    assert "tensorboard --logdir" in completed.stdout


@pytest.mark.slow
def test_the_sweep_prints_plain_progress_lines_with_the_eta_of_the_whole_sweep(sweep):
    _, completed = sweep
    assert "[sweep] 1/1 runs done | " in completed.stdout and "for the whole sweep" in completed.stdout
    assert "\r" not in completed.stdout and "\033[" not in completed.stdout  # not a terminal: no bar


def test_the_progress_line_gives_rate_and_eta_of_the_whole_sweep():
    assert sweep_line(0, 4, 30.0) == "[sweep] 0/4 runs done | 30 s elapsed, no run finished yet (no ETA)"
    line = sweep_line(1, 4, 600.0)
    assert "| 6.00 runs/h |" in line and "eta 30 min 00 s for the whole sweep" in line
    assert sweep_line(3, 4, 60.0, failed=1).startswith("[sweep] 3/4 runs done (1 failed) | 3.00 runs/min")
    assert sweep_line(4, 4, 120.0).endswith("| 2 min 00 s for the whole sweep")


def test_sb3_losses_and_training_returns_are_written(tmp_path):
    spec = tiny_spec("sac", "normal")  # 200 steps; SAC trains from step 100
    result = execute_run(spec.to_dict(), None, progress=lambda line: None, tensorboard_dir=str(tmp_path / "sac"))
    series = scalars(tmp_path / "sac")
    assert [step for step, _ in series["episode/return"]] == [50, 100, 150, 200]
    assert [step for step, _ in series["loss/actor_loss"]] == [150, 200]  # after its first updates
    assert "loss/critic_loss" in series and "train/ent_coef" in series
    assert same_points(series["evaluation/return"], [(r["step"], r["eval_mean"]) for r in result["records"]])
    assert "detection/event" not in series  # no detector


def test_a_chained_run_writes_the_normal_phase_it_inherited(tmp_path):
    damage, rom = tiny_spec("winflownets", "actuator_damage"), tiny_spec("winflownets", "reduced_rom")
    boards = [tmp_path / "tb" / spec.run_id for spec in (damage, rom)]
    _, second = execute_chain([damage.to_dict(), rom.to_dict()], [str(tmp_path / "a"), str(tmp_path / "b")],
                              progress=lambda line: None, tensorboard_dirs=[str(board) for board in boards])
    series = scalars(boards[1])
    assert same_points(series["evaluation/return"], [(r["step"], r["eval_mean"]) for r in second["records"]])
    assert series["fault/active"] == [(0, 0.0), (200, 1.0)]
    assert min(step for step, _ in series["episode/return"]) > 200  # its training scalars: the fault phase only


def test_a_resumed_run_logs_each_step_once(tmp_path):
    spec, board = tiny_spec("winflownets", "normal").to_dict(), tmp_path / "tb"
    with pytest.raises(Interrupt):  # stopped at its step-150 evaluation, after logging it: resumes at 100
        execute_run(spec, str(tmp_path / "checkpoint"), 0.0, interrupting_progress(4, []), str(board))
    assert [step for step, _ in scalars(board)["evaluation/return"]] == [0, 50, 100, 150]
    result = execute_run(spec, str(tmp_path / "checkpoint"), 0.0, lambda line: None, str(board))
    assert result["timing"]["resumed_from_step"] == 100
    series = scalars(board)
    assert same_points(series["evaluation/return"], [(r["step"], r["eval_mean"]) for r in result["records"]])
    assert [step for step, _ in series["episode/return"]] == list(range(50, 201, 50))


def test_detections_are_events_at_their_env_step(tmp_path):
    board = RunBoard(tmp_path)
    board.detection({"kind": "change", "env_step": 15250, "signal": 0.05})
    board.detection({"kind": "revert", "env_step": 24700})
    board.close()
    assert scalars(tmp_path)["detection/event"] == [(15250, 1.0), (24700, -1.0)]
    assert [scalar_group(name) for name in ("flow_loss", "retrieval_lr", "learning_rate", "ent_coef")] == [
        "loss", "learning_rate", "learning_rate", "train"]
