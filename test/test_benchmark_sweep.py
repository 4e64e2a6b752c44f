"""The `benchmark` CLI end to end at tiny budgets: files, report, resume, and refused arguments.

The sweep runs as a real subprocess (`python -m winflow_ros.benchmark`) with its spawn-context
worker pool, real MuJoCo, real WINFlowNets and SB3 training.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ros_helpers import alive, pool_workers, wait_until
from winflow_ros.benchmark import cli
from winflow_ros.benchmark.results import EVAL_COLUMNS, records_from_csv

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "--methods", "winflownets", "sac", "--conditions", "normal", "actuator_damage", "--seeds", "0",
    "--steps", "200", "--fault-steps", "100", "--eval-every", "100", "--eval-episodes", "3",
    "--set", "warmup_steps=100", "candidate_actions=64", "flow_actions=8", "flow_batch_episodes=2",
]
RUN_IDS = [f"{method}__{condition}__s0" for method in ("winflownets", "sac") for condition in ("normal", "actuator_damage")]


def run_benchmark(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    return subprocess.run(
        [sys.executable, "-m", "winflow_ros.benchmark", *args],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout,
    )


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    completed = run_benchmark(*TINY, "--workers", "2", "--out", str(out))
    assert completed.returncode == 0, completed.stdout + completed.stderr
    return out, completed


def test_the_sweep_writes_a_csv_and_a_json_per_run(sweep):
    out, _ = sweep
    for run_id in RUN_IDS:
        summary = json.loads((out / "runs" / f"{run_id}.json").read_text())
        records = records_from_csv((out / "runs" / f"{run_id}.csv").read_text())
        assert (out / "runs" / f"{run_id}.csv").read_text().splitlines()[0] == ",".join(EVAL_COLUMNS)
        assert summary["evaluations"] == len(records)
        assert summary["spec"]["seed"] == 0 and summary["seed"] == 0
        assert summary["timing"]["wall_s"] > 0 and summary["timing"]["env_steps_per_s"] > 0
        assert set(summary["metrics"]) == {"final_mean", "final_std", "final_evaluations", "sample_efficiency_steps"}
        fault_run = run_id.split("__")[1] == "actuator_damage"
        assert summary["measured_phase"] == ("fault" if fault_run else "normal")
        assert [record["phase_step"] for record in records if record["phase"] == "normal"] == [0, 100, 200]
        if fault_run:
            assert [record["phase_step"] for record in records if record["phase"] == "fault"] == [0, 100]
            assert "normal_phase_metrics" in summary
        measured = [record["eval_mean"] for record in records
                    if record["phase"] == summary["measured_phase"] and record["phase_step"] > 0]
        assert summary["metrics"]["final_mean"] == pytest.approx(sum(measured) / len(measured))  # never step 0
        assert summary["metrics"]["final_evaluations"] == len(measured)
    sac = json.loads((out / "runs" / "sac__normal__s0.json").read_text())["method_config"]
    assert (sac["algorithm"], sac["learning_rate"], sac["batch_size"], sac["net_arch"]) == ("SAC", 0.0003, 256, [256, 256])
    assert not any((out / "checkpoints").iterdir())  # resume state is removed once a run is complete


def test_progress_is_printed_per_evaluation(sweep):
    _, completed = sweep
    assert "[sac__actuator_damage__s0] fault 100/100 (run step 300/300) return" in completed.stdout
    assert "steps/s | ETA" in completed.stdout
    assert completed.stdout.count("[sweep] done ") == 4


def test_the_report_has_both_tables_and_the_plots(sweep):
    out, _ = sweep
    report = (out / "report" / "report.md").read_text()
    assert "| Model | Final Performance | Sample Efficiency (env steps) |" in report
    assert "| Model | AD: Final Perf. | AD: Sample Eff. (env steps) | Reduced ROM: Final Perf." in report
    table1 = report.split("## Table 1")[1].split("##")[0]
    assert "| SAC |" in table1 and "| WINFlowNets |" in table1
    for name in ("curves_normal.png", "curves_actuator_damage.png", "ci_width_winflownets.png"):
        data = (out / "report" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
        assert f"]({name})" in report


def test_the_report_command_redraws_with_other_settings(sweep):
    out, _ = sweep
    assert cli.main(["report", "--out", str(out), "--se-window", "2"]) == 0
    assert "every 2-evaluation window" in (out / "report" / "report.md").read_text()


def test_the_normal_phase_of_a_fault_run_repeats_the_normal_run(sweep):
    out, _ = sweep
    normal = records_from_csv((out / "runs" / "sac__normal__s0.csv").read_text())
    faulted = records_from_csv((out / "runs" / "sac__actuator_damage__s0.csv").read_text())
    strip = lambda rows: [(row["step"], row["eval_mean"], row["eval_std"]) for row in rows if row["phase"] == "normal"]  # noqa: E731
    assert strip(normal) == strip(faulted)


def test_rerunning_skips_complete_runs_and_redoes_a_corrupt_one(sweep):
    out, _ = sweep
    corrupt = out / "runs" / "winflownets__normal__s0.json"
    before_csv = (out / "runs" / "winflownets__normal__s0.csv").read_text()
    corrupt.write_text(corrupt.read_text()[:50])
    untouched = {run_id: (out / "runs" / f"{run_id}.json").stat().st_mtime_ns for run_id in RUN_IDS[1:]}
    completed = run_benchmark(*TINY, "--workers", "1", "--out", str(out))
    assert completed.returncode == 0, completed.stdout + completed.stderr
    assert "[sweep] redoing winflownets__normal__s0: " in completed.stdout and "not valid JSON" in completed.stdout
    for run_id in RUN_IDS[1:]:
        assert f"[sweep] skipping {run_id}: already complete" in completed.stdout
        assert (out / "runs" / f"{run_id}.json").stat().st_mtime_ns == untouched[run_id]
    json.loads(corrupt.read_text())
    after = records_from_csv((out / "runs" / "winflownets__normal__s0.csv").read_text())
    strip = lambda rows: [{k: v for k, v in row.items() if k != "wall_time_s"} for row in rows]  # noqa: E731
    assert strip(after) == strip(records_from_csv(before_csv))  # seeded: the redone run is the same run


def test_a_sweep_with_other_budgets_into_the_same_folder_is_refused(sweep):
    out, _ = sweep
    before = sorted((path.name, path.stat().st_mtime_ns) for path in (out / "runs").iterdir())
    args = [arg if arg != "200" else "300" for arg in TINY]  # --steps 300
    completed = run_benchmark(*args, "--out", str(out))
    assert completed.returncode == 2
    assert "made with other settings" in completed.stderr and "normal_steps: 200 there, 300 asked" in completed.stderr
    assert sorted((path.name, path.stat().st_mtime_ns) for path in (out / "runs").iterdir()) == before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--methods", "td3"], "invalid choice: 'td3'"),
        (["--conditions", "normal", "normal"], "--conditions lists one twice"),
        (["--seeds", "0", "0"], "--seeds lists a seed twice"),
        (["--seeds", "-1"], "expected an integer >= 0"),
        (["--eval-every", "75", "--steps", "150"], "multiple of the episode length 50"),
        (["--steps", "250", "--eval-every", "100"], "--steps must be a positive multiple of --eval-every"),
        (["--workers", "0"], "expected a positive integer"),
        (["--set", "no_such_field=1"], "unknown config field(s): no_such_field"),
        (["--set", "warmup_steps=-5"], "warmup_steps must be an int in [0, inf)"),
        (["--set", "seed=3"], "seed is set per run by --methods/--seeds"),
        (["--set", "warmup_steps"], "expected FIELD=VALUE"),
        (["--methods", "sac", "--set", "warmup_steps=10"], "configure WINFlowNets methods, and none is selected"),
        (["--ray-address", "localhost"], "--ray-address must be host:port"),
        (["--se-window", "0"], "expected a positive integer"),
        (["--se-rel-tol", "0", "--se-abs-tol", "0"], "both 0"),
        (["--checkpoint-interval", "-1"], "expected a finite number >= 0"),
    ],
)
def test_bad_arguments_are_refused_before_anything_runs(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--out", str(out), *args])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_out_must_be_given_and_be_a_folder(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--methods", "sac"])
    assert "--out" in capsys.readouterr().err
    afile = tmp_path / "file"
    afile.write_text("x")
    with pytest.raises(SystemExit):
        cli.main(["--out", str(afile)])
    assert "is not a folder" in capsys.readouterr().err


def test_report_of_a_folder_without_runs_is_an_error(tmp_path, capsys):
    assert cli.main(["report", "--out", str(tmp_path)]) == 2
    assert "no completed runs" in capsys.readouterr().err


def test_the_benchmark_imports_no_ros():
    code = "import sys, winflow_ros.benchmark.cli; sys.exit(any(m.split('.')[0] in ('rclpy', 'rosidl_runtime_py') for m in sys.modules))"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, timeout=60).returncode == 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_sweep_leaves_no_worker_training(tmp_path):
    """SIGKILL of the driver (no handler runs) must not leave its pool's runs training on as orphans."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    log, workers = tmp_path / "log.txt", []
    long_run = [arg if arg not in ("200", "100") else "100000" for arg in TINY]
    with log.open("w") as output:
        driver = subprocess.Popen([sys.executable, "-m", "winflow_ros.benchmark", *long_run, "--methods", "winflownets",
                                   "--conditions", "normal", "--workers", "1", "--out", str(tmp_path / "out")],
                                  cwd=REPO, env=env, stdout=output, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while "normal 0/100000" not in log.read_text():  # the worker trains
            assert driver.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        workers += pool_workers(driver.pid)
        assert len(workers) == 1
        driver.kill()
        driver.wait(timeout=10)
        wait_until(lambda: not alive(workers[0]), timeout=20, what="the sweep's worker to exit with its killed driver")
    finally:
        driver.kill()
        driver.wait()
        for pid in filter(alive, workers):  # a failed check must not leave the orphan training either
            os.kill(pid, signal.SIGKILL)
