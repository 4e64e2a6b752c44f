"""Main-job options that need no graph: --learning-config, parameter text, the default warm-up."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from winflow_common.graph import EpisodeRecord
from winflow_ros.flownets import WINFlowNetsConfig
from winflow_ros.main_job.children import REPO_ROOT, repository_relative, ros_parameter_text
from winflow_ros.main_job.cli import default_warmup, learning_overrides, parse_args
from winflow_ros.main_job.pace import PhaseClock

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("value", [1e-05, 3e-4, 0.001, 30.0, 100.0, 1e20, -2.5, 0.0])
def test_float_parameter_text_reads_back_as_the_same_float(value: float) -> None:
    # `-p name:=text` values are YAML scalars: '1e-05' would be a string, '1.0e-05' is a float.
    parsed = yaml.safe_load(ros_parameter_text(value))
    assert isinstance(parsed, float) and parsed == value


def test_int_bool_and_string_parameter_text() -> None:
    assert [yaml.safe_load(ros_parameter_text(v)) for v in (1000, "episodes", True)] == [1000, "episodes", True]


def test_learning_config_passes_every_field_but_the_jobs_own() -> None:
    overrides = learning_overrides(REPO / "config" / "winflownets_paper.yaml")
    preset = WINFlowNetsConfig.from_yaml(REPO / "config" / "winflownets_paper.yaml").to_dict()
    assert set(overrides) == set(preset) - {"seed", "variant", "warmup_steps"}
    assert overrides["flow_reward"] == "exp_dense" and overrides["flow_batch"] == "episodes"
    assert learning_overrides(None) == {}


def test_bad_learning_config_is_refused_before_anything_starts(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("flow_beta: -1.0\n")
    with pytest.raises(SystemExit) as stop:
        parse_args(["--learning-config", str(bad), "--out", str(tmp_path / "run")])
    assert stop.value.code == 2 and "flow_beta must be a float in (0, inf)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--learning-config", str(tmp_path / "missing.yaml")])
    assert not (tmp_path / "run").exists()


def test_default_warmup_is_the_cores_capped_at_a_fifth() -> None:
    assert default_warmup(30_000) == WINFlowNetsConfig().warmup_steps == 2000
    assert default_warmup(1500) == 300 and default_warmup(100) == 50


def test_a_non_empty_out_folder_is_refused(tmp_path: Path, capsys) -> None:
    (tmp_path / "old_run").mkdir()
    (tmp_path / "old_run" / "run.json").write_text("{}")
    with pytest.raises(SystemExit) as stop:
        parse_args(["--out", str(tmp_path / "old_run")])
    assert stop.value.code == 2 and "exists and is not an empty folder" in capsys.readouterr().err
    assert (tmp_path / "old_run" / "run.json").read_text() == "{}"
    (tmp_path / "empty").mkdir()
    assert parse_args(["--out", str(tmp_path / "empty")]).out == tmp_path / "empty"


def test_run_json_paths_are_relative_to_the_repository() -> None:
    command = [f"{REPO_ROOT}/.venv/bin/python", "-m", "winflow_ros.main_job", "--params-file",
               f"{REPO_ROOT}/config/sim.yaml", "-p", f"output:={REPO_ROOT}/runs/a/bag", "/tmp/x", f"/tmp{REPO_ROOT}/y"]
    assert repository_relative(command) == (".venv/bin/python -m winflow_ros.main_job --params-file config/sim.yaml "
                                            f"-p output:=runs/a/bag /tmp/x /tmp{REPO_ROOT}/y")
    assert repository_relative([str(REPO_ROOT)]) == "."


def test_progress_rate_is_the_current_phases_own() -> None:
    def episode(phase: str, env_steps: int) -> EpisodeRecord:
        return EpisodeRecord(episode=env_steps // 50, env_steps=env_steps, episode_return=-10.0, phase=phase)

    clock = PhaseClock()
    assert clock.rate(episode("warmup", 50), now=0.0) is None
    assert clock.rate(episode("warmup", 1050), now=1.0) == 1000.0  # warm-up: fast
    assert clock.rate(episode("dual", 1100), now=2.0) is None      # a new phase: measured afresh
    assert clock.rate(episode("dual", 1200), now=4.0) == 50.0


def test_the_exported_ros_domain_is_the_default_and_the_job_says_why(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("ROS_DOMAIN_ID", "61")
    args = parse_args(["--out", str(tmp_path / "a")])
    assert (args.domain_id, args.domain_source) == (61, "the exported ROS_DOMAIN_ID")
    assert parse_args(["--out", str(tmp_path / "b"), "--domain-id", "7"]).domain_id == 7
    monkeypatch.delenv("ROS_DOMAIN_ID")
    args = parse_args(["--out", str(tmp_path / "c")])
    assert 201 <= args.domain_id <= 230 and "no ROS_DOMAIN_ID exported" in args.domain_source
    monkeypatch.setenv("ROS_DOMAIN_ID", "300")
    with pytest.raises(SystemExit):
        parse_args(["--out", str(tmp_path / "d")])


def test_the_eta_is_for_the_whole_run_and_weighs_the_slower_dual_phase() -> None:
    from winflow_ros.main_job.pace import DUAL_SLOWDOWN, progress_line, whole_run_eta

    warmup = EpisodeRecord(episode=10, env_steps=500, episode_return=-40.0, phase="warmup")
    eta, basis = whole_run_eta(warmup, steps=30_000, warmup_steps=2000, rate=350.0)
    assert eta == pytest.approx(1500 / 350 + 28_000 * DUAL_SLOWDOWN / 350) and "estimated" in basis
    dual = EpisodeRecord(episode=400, env_steps=20_000, episode_return=-6.0, phase="dual")
    assert whole_run_eta(dual, steps=30_000, warmup_steps=2000, rate=50.0) == (200.0, "at the dual-phase rate")
    line = progress_line(warmup, 30_000, 350.0, 2000)
    assert "500/30000 env steps | episode 10" in line and "eta 9 min 24 s for the whole run" in line
