"""The main job end to end: every node its own process over real DDS, a short budget, bag and report checked."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from rosbags.highlevel import AnyReader

from ros_helpers import REPO_ROOT, ros_env

pytestmark = [pytest.mark.ros_graph, pytest.mark.slow]

STEPS, WARMUP = 2000, 500


def test_main_job_trains_switches_a_fault_and_reports(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "winflow_ros.main_job", "--steps", str(STEPS), "--warmup-steps", str(WARMUP),
         "--fault", "actuator_damage", "--fault-at", "0.5", "--out", str(out), "--tensorboard",
         "--domain-id", os.environ["ROS_DOMAIN_ID"]],
        cwd=REPO_ROOT, env=ros_env(), capture_output=True, text=True, timeout=400)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    for name in ("policy", "fault_injector", "sim", "recorder"):
        assert f"stopped {name} (exit code 0)" in result.stdout, result.stdout[-3000:] + result.stderr[-3000:]
    assert f"/{STEPS} env steps | episode" in result.stdout  # progress lines
    assert "fault 'actuator_damage' switched on at" in result.stdout

    bag = out / "bag"
    assert yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["storage_identifier"] \
        == "mcap"
    episodes, faults, sim_status, marker_arrays = [], [], [], []
    with AnyReader([bag]) as reader:
        for connection, _, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            if connection.topic == "/arm_markers":
                assert connection.msgtype == "visualization_msgs/msg/MarkerArray"
                marker_arrays.append(msg)
            elif connection.topic == "/learning/episode":
                episodes.append(json.loads(msg.data))
            elif connection.topic == "/fault_events":
                faults.append(json.loads(msg.data))
            elif connection.topic == "/diagnostics":
                sim_status += [{kv.key: kv.value for kv in s.values}
                               for s in msg.status if s.name.startswith("reacher_sim")]
    # Every training episode from the first on, warm-up then dual training, to the budget; after every 20
    # dual-phase training episodes (config/policy.yaml) a round of 5 evaluation episodes that add no env steps.
    training = [e for e in episodes if not e["evaluation"]]
    assert [e["env_steps"] for e in training] == list(range(50, STEPS + 1, 50))
    phases = [e["phase"] for e in training]
    assert phases == ["warmup"] * (WARMUP // 50) + ["dual"] * ((STEPS - WARMUP) // 50)
    evaluation = [e for e in episodes if e["evaluation"]]
    assert [(e["phase"], e["env_steps"], e["evaluation_round"], e["evaluation_index"]) for e in evaluation] == [
        ("dual", WARMUP + 1000, 1, index) for index in range(5)]
    # The switch reached the sim: the injector confirmed it, the sim's own diagnostics show the damage.
    assert [f["fault"] for f in faults] == ["none", "actuator_damage"]
    assert sim_status[0]["fault_active"] == "false" and sim_status[-1]["fault_active"] == "true"
    assert json.loads(sim_status[-1]["actuator_scale"]) == [0.25, 0.25]

    report = (out / "report.md").read_text()
    assert "| warmup | 0 - 500 |" in report and "| dual | 500 - 2000 |" in report
    row = next(line for line in report.splitlines() if line.startswith("| 1 | actuator_damage"))
    # One fault step everywhere: the console's switch, the report, summary.json (the episode that reached 1000).
    assert "fault 'actuator_damage' switched on at 1000 env steps" in result.stdout
    assert int(row.split("|")[3]) == 1000 and json.loads((out / "summary.json").read_text())["fault_step"] == 1000
    assert "[main_job] fault actuator_damage at 1000 steps" in result.stdout
    assert "[ERROR]" not in (out / "logs" / "fault_injector.log").read_text()  # it waited for the sim
    run_json = (out / "run.json").read_text()
    assert str(REPO_ROOT) + os.sep not in run_json  # repository paths are relative
    assert "- episodes: 40, env steps: 2000, evaluation episodes: 5" in report
    assert "Mean return of the last 1 evaluation rounds" in report  # one round of 5 fixed-target episodes
    assert "python -m winflow_ros.main_job --steps 2000" in report
    assert (out / "learning_curve.png").read_bytes().startswith(b"\x89PNG")
    assert json.loads((out / "run.json").read_text())["fault_step"] == STEPS // 2
    assert {p.name for p in (out / "logs").iterdir()} == {"recorder.log", "sim.log", "fault_injector.log",
                                                         "policy.log"}
    # The arm for Foxglove / RViz in the bag, and its clip before and after the fault in the report.
    assert len(marker_arrays) > 10 and {m.ns for m in marker_arrays[-1].markers} >= {"links", "fingertip", "target"}
    assert "![the arm before and after each fault switch](arm_clip.png)" in report
    assert (out / "arm_clip.mp4").stat().st_size > 10_000 and (out / "arm_clip.png").read_bytes().startswith(b"\x89PNG")
    # TensorBoard: the policy's scalars, read back as TensorBoard reads them.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    assert {"episode/return", "evaluation/return", "evaluation/round_mean", "loss/flow_loss", "loss/retrieval_loss",
            "learning_rate/retrieval_lr", "phase/index", "fault/active"} <= scalars, scalars
    assert [e.step for e in events.Scalars("episode/return")] == list(range(50, STEPS + 1, 50))
    assert [e.value for e in events.Scalars("episode/return")] == pytest.approx([e["return"] for e in training])
    assert [e.value for e in events.Scalars("fault/active")][-1] == 1.0
    assert [e.step for e in events.Scalars("evaluation/round_mean")] == [WARMUP + 1000]


def test_ctrl_c_stops_every_node_cleanly_and_still_reports(tmp_path: Path) -> None:
    """Ctrl-C in the middle of training: exit status 130, every node stopped with exit code 0, a report."""
    out = tmp_path / "run"
    job = subprocess.Popen(
        [sys.executable, "-m", "winflow_ros.main_job", "--steps", "100000", "--out", str(out),
         "--domain-id", os.environ["ROS_DOMAIN_ID"]],
        cwd=REPO_ROOT, env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in job.stdout:  # the first progress line comes after 10 episodes
            lines.append(line)
            if "/100000 env steps | episode" in line:
                job.send_signal(signal.SIGINT)
                break
        output = "".join(lines) + job.communicate(timeout=120)[0]
    finally:
        job.kill()
    assert job.returncode == 130, output[-3000:]
    assert "[main_job] SIGINT: stopping the nodes, reporting what was recorded" in output
    for name in ("policy", "fault_injector", "sim", "recorder"):
        assert f"stopped {name} (exit code 0)" in output, output[-3000:]
    assert "Traceback" not in output
    assert "- episodes: " in (out / "report.md").read_text()


def test_the_node_line_up_names_real_executables_and_parameter_files_and_the_launch_file_uses_it() -> None:
    """`launch` is not installable here: check graph.NODES against setup.py and config/, and the launch file's use of it."""
    import ast
    import re

    from winflow_common import graph

    console_scripts = dict(re.findall(r'"(\w+) = ([\w.]+):main"', (REPO_ROOT / "setup.py").read_text()))
    assert [spec.key for spec in graph.NODES] == ["recorder", "sim", "fault_injector", "policy"]  # recorder first
    for spec in graph.NODES:
        assert console_scripts[spec.executable] == spec.module
        assert (REPO_ROOT / "config" / spec.params_file).is_file(), spec.params_file
    tree = ast.parse((REPO_ROOT / "launch" / "winflow.launch.py").read_text())
    (launch,) = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description"]
    (overrides,) = [n.value for n in ast.walk(launch) if isinstance(n, ast.Assign)
                    and any(isinstance(t, ast.Name) and t.id == "overrides" for t in n.targets)]
    assert [key.value for key in overrides.keys] == [spec.key for spec in graph.NODES]
    assert any(isinstance(n, ast.Attribute) and n.attr == "NODES" for n in ast.walk(launch))