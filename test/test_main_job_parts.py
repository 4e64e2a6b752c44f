"""The main job's parts that need no graph: node command lines and environment, the nodes' overrides,
run.json, stopping the node processes in order, a run without a bag."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from winflow_common import graph
from winflow_ros.main_job.children import REPO_ROOT, Child, node_command, run_environment
from winflow_ros.main_job.cli import parse_args
from winflow_ros.main_job.report import write_report
from winflow_ros.main_job.supervisor import CHECKPOINT_EVERY, node_overrides, stop_nodes, write_run_json

# A stand-in node: ready at once, exits with CODE on SIGINT (as a node's clean stop does with 0).
NODE = ("import signal, sys, time; signal.signal(signal.SIGINT, lambda *_: (print('stopping'), sys.exit({code}))); "
        "print('up', flush=True); time.sleep(60)")


def test_a_node_command_is_its_module_params_file_and_typed_overrides() -> None:
    command = node_command("sim_bridge.sim_node", Path("/cfg/sim.yaml"), {"seed": 3, "rate_hz": 1e-05, "mode": "x"})
    assert command == [sys.executable, "-m", "sim_bridge.sim_node", "--ros-args", "--params-file", "/cfg/sim.yaml",
                       "-p", "seed:=3", "-p", "rate_hz:=1.0e-05", "-p", "mode:=x"]


def test_the_run_environment_keeps_dds_on_this_machine_and_the_domain_of_the_run(monkeypatch) -> None:
    monkeypatch.setenv("PYTHONPATH", "/elsewhere")
    env = run_environment(87)
    assert (env["ROS_DOMAIN_ID"], env["ROS_AUTOMATIC_DISCOVERY_RANGE"]) == ("87", "LOCALHOST")
    assert env["PYTHONPATH"].split(":") == [str(REPO_ROOT), "/elsewhere"] and env["PYTHONUNBUFFERED"] == "1"


def test_every_node_gets_its_overrides_and_the_jobs_options_win_over_a_learning_config(tmp_path: Path) -> None:
    args = parse_args(["--out", str(tmp_path / "run"), "--seed", "4", "--variant", "cflownets", "--storage", "sqlite3",
                       "--learning-config", str(REPO_ROOT / "config" / "winflownets_paper.yaml")])
    overrides = node_overrides(args, tmp_path)
    assert set(overrides) == {spec.key for spec in graph.NODES}
    assert overrides["recorder"] == {"output": tmp_path / "bag", "storage": "sqlite3"}
    assert overrides["sim"] == {"mode": "lockstep", "seed": 4}
    policy = overrides["policy"]
    assert (policy["variant"], policy["seed"], policy["warmup_steps"]) == ("cflownets", 4, args.warmup_steps)
    assert policy["flow_reward"] == "exp_dense" and policy["checkpoint_every_episodes"] == CHECKPOINT_EVERY
    assert "tensorboard_dir" not in policy
    args.tensorboard = True
    assert node_overrides(args, tmp_path)["policy"]["tensorboard_dir"] == tmp_path / "tensorboard"


def test_run_json_holds_the_run_and_every_node_command(tmp_path: Path) -> None:
    args = parse_args(["--out", str(tmp_path / "run"), "--steps", "1000", "--fault-at", "0.3"])
    children = {"sim": Child("sim", [sys.executable, "-m", "sim_bridge.sim_node", str(REPO_ROOT / "config")],
                             tmp_path / "sim.log")}
    write_run_json(args, tmp_path, 300, children)
    run = json.loads((tmp_path / "run.json").read_text())
    assert (run["steps"], run["fault"], run["fault_step"], run["domain_id"]) == (1000, "actuator_damage", 300,
                                                                                args.domain_id)
    assert run["nodes"]["sim"].endswith("-m sim_bridge.sim_node config") and "-m winflow_ros.main_job" in run["command"]


def _started(tmp_path: Path, codes: dict[str, int]) -> list[Child]:
    tmp_path.mkdir(exist_ok=True)
    children = [Child(name, [sys.executable, "-c", NODE.format(code=code)], tmp_path / f"{name}.log")
                for name, code in codes.items()]
    for child in children:
        child.start(run_environment(88))
    for child in children:  # each has its SIGINT handler before it is stopped
        while "up" not in child.log_path.read_text():
            assert child.alive()
    return children


def test_nodes_stop_last_started_first_and_one_that_fails_to_stop_fails_the_job(tmp_path: Path, capsys) -> None:
    assert stop_nodes(_started(tmp_path, {"recorder": 0, "sim": 3, "policy": 0})) is False
    captured = capsys.readouterr()
    assert [line.split()[2] for line in captured.out.splitlines() if "stopped" in line] == ["policy", "sim", "recorder"]
    assert "sim did not stop cleanly; the end of its log:\nup\nstopping" in captured.err
    assert "recorder did not" not in captured.err and "policy did not" not in captured.err
    assert stop_nodes(_started(tmp_path / "again", {"recorder": 0, "policy": 0})) is True


def test_a_run_without_a_bag_has_no_report(tmp_path: Path) -> None:
    assert write_report(tmp_path, clip=False) is False
    assert list(tmp_path.iterdir()) == []


def test_python_dash_m_runs_the_command_line(tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "winflow_ros.main_job", "--steps", "10", "--out", str(tmp_path / "r")],
                            capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert result.returncode == 2 and "--steps must be at least one episode (50)" in result.stderr
    assert result.stderr.startswith("usage: python -m winflow_ros.main_job") and not (tmp_path / "r").exists()
