"""The bench scripts as a user runs them: a killed comparison leaves no run training; the probes' own helpers."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ros_helpers import alive, pool_workers, wait_until

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_comparison_leaves_no_worker_training(tmp_path):
    """SIGKILL of `compare --jobs 2` (no handler runs) must not leave its pool's two runs training as orphans."""
    command = [sys.executable, str(REPO / "bench" / "bench_learning.py"), "compare", "--steps", "100000",
               "--seeds", "0", "1", "--jobs", "2"]
    workers: list[int] = []
    driver = subprocess.Popen(command, cwd=tmp_path, env=dict(os.environ), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        wait_until(lambda: driver.poll() is not None or len(pool_workers(driver.pid)) == 2, timeout=120,
                   what="the comparison's two workers")
        assert driver.poll() is None, "the comparison exited before its workers trained"
        workers += pool_workers(driver.pid)
        driver.kill()
        driver.wait(timeout=10)
        wait_until(lambda: not any(alive(pid) for pid in workers), timeout=20,
                   what="the comparison's workers to exit with their killed driver")
    finally:
        driver.kill()
        driver.wait()
        for pid in filter(alive, workers):  # a failed check must not leave the orphans training either
            os.kill(pid, signal.SIGKILL)


def run_bench(tmp_path: Path, *arguments: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "bench" / "bench_learning.py"), *arguments], cwd=tmp_path,
                          env=dict(os.environ), capture_output=True, text=True, timeout=300)


TINY = "flow_hidden=16,retrieval_hidden=16,candidate_actions=64,flow_updates_per_episode=2,warmup_steps=200"


def test_greedy_evaluates_f_and_its_average_on_the_same_points_and_needs_an_average(tmp_path):
    result = run_bench(tmp_path, "greedy", "--steps", "400", "--eval-every", "200", "--seeds", "0", "--since", "0",
                       "--config", f"tiny:{TINY},greedy_average_rate=0.1", "--out", "points.json")
    assert result.returncode == 0, result.stderr
    (run,) = json.loads((tmp_path / "points.json").read_text())
    assert [point[0] for point in run["points"]] == [200, 400]
    assert all(len(point) == 3 and all(math.isfinite(value) for value in point) for point in run["points"])
    assert "tiny: average minus F, final:" in result.stdout
    refused = run_bench(tmp_path, "greedy", "--steps", "400", "--seeds", "0", "--config", f"plain:{TINY}")
    assert refused.returncode != 0 and "has no greedy_average_rate" in refused.stderr


def test_update_bench_profiles_the_dual_phase_and_times_fs_passes_against_the_module_pass(tmp_path):
    def run(*arguments: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(REPO / "bench" / "bench_update.py"), *arguments], cwd=tmp_path,
                              env=dict(os.environ), capture_output=True, text=True, timeout=300)

    forward = run("forward", "--calls", "1", "--rounds", "1")
    assert forward.returncode == 0, forward.stderr
    differences = [float(line.rsplit(" ", 1)[1]) for line in forward.stdout.splitlines() if "largest difference" in line]
    assert len(differences) == 3 and max(differences) < 1e-4  # the default F's fast pass computes the module's values
    assert forward.stdout.count("of the nn.Module pass") == 9
    profiled = run("profile", "--steps", "50", "--top", "5")
    assert profiled.returncode == 0, profiled.stderr
    lines = profiled.stdout.splitlines()
    rows = lines[next(index for index, line in enumerate(lines) if line.startswith("operator")) + 1:]
    assert len(rows) == 5 and all("%" in row for row in rows)


def test_outflow_reports_every_estimator_of_a_saved_agent(tmp_path):
    sys.path.insert(0, str(REPO))
    from winflow_ros.env import task
    from winflow_ros.env.gym_env import make_env
    from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig
    from winflow_ros.flownets.trainer import run_episode

    config = WINFlowNetsConfig(flow_hidden=16, retrieval_hidden=16, candidate_actions=64, flow_updates_per_episode=2,
                               warmup_steps=100)
    agent = WINFlowNetsAgent(config, task.OBSERVATION_SIZE, task.ACTION_SIZE)
    env = make_env(seed=0)
    while agent.env_steps < 150:
        run_episode(env, agent)
    agent.save(tmp_path / "agent.ckpt")
    result = run_bench(tmp_path, "outflow", "agent.ckpt", "--states", "16")
    assert result.returncode == 0, result.stderr
    rows = [line for line in result.stdout.splitlines() if "rmse" in line]
    assert [row.split(":")[0].strip() for row in rows] == [
        "uniform 8", "uniform 16", "uniform 32", "uniform 64",
        "stratified 4x4", "stratified 4x6", "stratified 4x8", "stratified 8x8"]


def test_value_check_splits_the_buffer_at_the_switch_and_reports_every_group(tmp_path):
    """bench_value_check dates stored transitions by their age: the ones after the switch are exactly the newest."""
    import numpy as np

    sys.path.insert(0, str(REPO))
    from winflow_ros.env import task
    from winflow_ros.env.gym_env import make_env
    from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig
    from winflow_ros.flownets.trainer import run_episode

    value_check = _bench_module("bench_value_check")

    config = WINFlowNetsConfig(flow_hidden=16, retrieval_hidden=16, candidate_actions=64, flow_updates_per_episode=2,
                               warmup_steps=100)
    agent = WINFlowNetsAgent(config, task.OBSERVATION_SIZE, task.ACTION_SIZE)
    for fault, until in (("none", 150), ("reduced_rom", 250)):
        env = make_env(fault, seed=0)
        while agent.env_steps < until:
            run_episode(env, agent)
    groups = value_check.stored_groups(agent, switch_step=150)
    _, _, newest_children = agent.flow_buffer.last_transitions(100)
    after = np.concatenate([children for label, _, children in groups if label.startswith("after")])
    assert len(after) == 100 and len(groups[0][2]) == 150
    assert sorted(map(bytes, after)) == sorted(map(bytes, newest_children))
    away, pinned = groups[1][2], groups[2][2]
    assert value_check.state_at_limit(pinned).all() and not value_check.state_at_limit(away).any()

    agent.save(tmp_path / "agent.ckpt")
    result = subprocess.run([sys.executable, str(REPO / "bench" / "bench_value_check.py"), "agent.ckpt",
                             "--switch-step", "150", "--episodes", "1"], cwd=tmp_path, env=dict(os.environ),
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "greedy under reduced_rom: return" in result.stdout
    assert result.stdout.count("stored, ") == 3


def _bench_module(name: str):
    import importlib.util

    sys.path.insert(0, str(REPO / "bench"))  # as when run as a script: the probes import each other
    spec = importlib.util.spec_from_file_location(name, REPO / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_adaptation_probe_merges_saved_files_counting_each_normal_phase_once():
    merge_saved = _bench_module("bench_adaptation").merge_saved
    normal = {"seed": 0, "path": "n0", "false_alarms": 1, "seconds": 1.0}
    run = {"name": "default", "fault": "reduced_rom", "seed": 0, "curve": [[0, -5.0]]}
    first = {"normals": [normal], "runs": [run, {**run, "name": "noreact"}]}
    second = {"normals": [normal, {**normal, "seed": 1, "false_alarms": 0}],
              "runs": [{**run, "curve": [[0, -6.0]]}, {**run, "seed": 1}]}
    normals, runs = merge_saved([first, second])
    assert sorted(n["seed"] for n in normals) == [0, 1] and sum(n["false_alarms"] for n in normals) == 1
    assert sorted((r["name"], r["seed"]) for r in runs) == [("default", 0), ("default", 1), ("noreact", 0)]
    assert next(r for r in runs if (r["name"], r["seed"]) == ("default", 0))["curve"] == [[0, -6.0]]


def test_adaptation_probe_reads_a_longer_run_at_a_shorter_length():
    up_to = _bench_module("bench_adaptation").up_to
    run = {"name": "default", "fault": "reduced_rom", "seed": 0, "sampled_final": -4.0,
           "curve": [[step, -step / 1000] for step in range(0, 5001, 1000)],
           "detections": [{"kind": "change", "after_switch": 300}, {"kind": "change", "after_switch": 4200}]}
    cut = up_to(run, 3000)
    assert cut["curve"][-1] == [3000, -3.0] and len(cut["curve"]) == 4
    assert [d["after_switch"] for d in cut["detections"]] == [300] and cut["sampled_final"] != cut["sampled_final"]
    assert run["curve"][-1] == [5000, -5.0]   # the run itself is left as it was
    with pytest.raises(SystemExit, match="before --final-at 6000"):
        up_to(run, 6000)


def test_adaptation_probe_caches_sacs_normal_phase_whole_or_not_at_all(tmp_path):
    """The SAC cache's files are written under temporary names and moved into place, the buffer last; a torn one
    (from a kill, before this) is trained again and replaced, and a whole one is reused as it is."""
    sac_normal_phase = _bench_module("bench_adaptation").sac_normal_phase
    torn = tmp_path / "sac_normal_s0_150"
    torn.mkdir()
    (torn / "model.zip").write_bytes(b"torn")
    assert sac_normal_phase((0, 150, str(tmp_path))) == {"seed": 0, "path": str(torn)}
    assert sorted(path.name for path in tmp_path.iterdir()) == ["sac_normal_s0_150"]  # no temporary file left
    assert sorted(path.name for path in torn.iterdir()) == ["model.zip", "replay.pkl"]
    assert (torn / "model.zip").read_bytes() != b"torn"
    written = (torn / "replay.pkl").stat().st_mtime_ns
    sac_normal_phase((0, 150, str(tmp_path)))
    assert (torn / "replay.pkl").stat().st_mtime_ns == written


def test_adaptation_probe_runs_the_references_alone_when_asked(tmp_path):
    """--references-only: the fresh learners under the fault, no normal phase trained (the cache stays empty)."""
    script = [sys.executable, str(REPO / "bench" / "bench_adaptation.py"), "--references-only", "--seeds", "0",
              "--faults", "actuator_damage", "--cache", str(tmp_path / "cache")]
    refused = subprocess.run(script, env=dict(os.environ), capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and "--references-only needs --sac, --fresh, --sac-transfer or --sac-reaction" in refused.stderr
    result = subprocess.run(script + ["--fresh", "--fault-steps", "200", "--eval-every", "100", "--out",
                                      str(tmp_path / "refs.json")], env=dict(os.environ),
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    saved = json.loads((tmp_path / "refs.json").read_text())
    assert saved["normals"] == [] and [(run["name"], len(run["curve"])) for run in saved["runs"]] == [
        ("fresh WINFlowNets", 2)]
    assert "fresh WINFlowNets" in result.stdout and not (tmp_path / "cache").exists()


def test_coverage_keeps_old_states_inside_the_reduced_range_and_drops_those_far_beyond_it():
    """bench_coverage on Reacher-like child states (cos q, sin q, target, velocities, fingertip - target, 0), both
    angles uniform over the circle: the states inside the range are covered by a spread of themselves, hardly
    any of those 0.7 rad or more beyond it."""
    import numpy as np

    coverage = _bench_module("bench_coverage")
    rng = np.random.default_rng(0)
    count = 20_000
    angles = rng.uniform(-np.pi, np.pi, (count, 2))
    target, velocity = rng.uniform(-0.2, 0.2, (count, 2)), rng.normal(0.0, 1.0, (count, 2))
    tip = 0.1 * np.stack([np.cos(angles[:, 0]) + np.cos(angles.sum(1)), np.sin(angles[:, 0]) + np.sin(angles.sum(1))], 1)
    states = np.concatenate([np.cos(angles), np.sin(angles), target, velocity, tip - target, np.zeros((count, 1))], 1)
    beyond, rows = coverage.coverage_by_angle(states, 2048)
    assert abs(beyond - (1 - 1.5 / np.pi)) < 0.02
    shares = {low: share for low, _, _, share in rows}
    assert min(shares[0.0], shares[1.0]) > 0.8 and shares[2.2] < 0.05, shares


def test_adaptation_probe_caches_each_base_config_apart_with_its_curve_and_goes_on_on_the_intact_arm(tmp_path):
    """--normal-config trains the changed config into a cache file of its own, with its learning curve; every
    --config starts from it; `--faults none` keeps training the agent on the intact arm."""
    from winflow_ros.flownets import WINFlowNetsAgent

    module = _bench_module("bench_adaptation")
    default_discount = module.default_config().discount
    assert module.normal_phase_path("C", 1, 500, {}).name == "normal_s1_500.ckpt"  # the default's name, as before
    cache, out = tmp_path / "cache", tmp_path / "runs.json"
    result = subprocess.run(
        [sys.executable, str(REPO / "bench" / "bench_adaptation.py"), "--seeds", "0", "--normal-steps", "300",
         "--fault-steps", "100", "--eval-every", "100", "--faults", "none", "--normal-config", "discount=0.9",
         "--config", "base:", "--config", "g85:discount=0.85", "--cache", str(cache), "--out", str(out)],
        env=dict(os.environ), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    saved = json.loads(out.read_text())
    assert saved["normal_config"] == {"discount": 0.9}
    assert [step for step, _ in saved["normals"][0]["curve"]] == [100, 200, 300]
    assert WINFlowNetsAgent.load(cache / "normal_s0_300_discount=0.9.ckpt").config.discount == 0.9
    assert sorted((run["name"], run["fault"], len(run["curve"])) for run in saved["runs"]) == [
        ("base", "none", 2), ("g85", "none", 2)]
    # each config's changes are printed against the base: the base config itself has none
    assert "| {}" in result.stdout and "| {'discount': 0.85}" in result.stdout
    assert "none: zero torque" in result.stdout
    # A cached phase of other settings under the asked-for name (as after a change of the default) is refused.
    (cache / "normal_s0_300_discount=0.9.ckpt").rename(cache / "normal_s0_300.ckpt")
    refused = subprocess.run(
        [sys.executable, str(REPO / "bench" / "bench_adaptation.py"), "--seeds", "0", "--normal-steps", "300",
         "--fault-steps", "100", "--faults", "none", "--cache", str(cache)],
        env=dict(os.environ), capture_output=True, text=True, timeout=300)
    assert refused.returncode == 1 and f"'discount': (0.9, {default_discount})" in refused.stderr, refused.stderr


def test_adaptation_probe_replays_a_saved_flow_runs_reaction_on_transferred_sac(tmp_path):
    """--sac-reaction: SAC from the same normal phase as transferred SAC, equal to it up to the replayed
    detection and different after it (the batch share since the change and the reset output layers)."""
    saved = tmp_path / "flows.json"
    detection = {"kind": "change", "env_step": 350, "change_step": 320, "after_switch": 50, "reacted": True,
                 "flow_reset": "last"}
    run = {"name": "flows", "fault": "actuator_damage", "seed": 0, "curve": [[0, -5.0]], "repair_step": 200,
           "detections": [detection, {**detection, "env_step": 380, "after_switch": 80, "reacted": False}]}
    saved.write_text(json.dumps({"runs": [run]}))
    script = [sys.executable, str(REPO / "bench" / "bench_adaptation.py"), "--references-only", "--seeds", "0",
              "--normal-steps", "300", "--fault-steps", "200", "--eval-every", "50", "--faults", "actuator_damage",
              "--sac-transfer", "--sac-reaction", str(saved), "--cache", str(tmp_path / "cache"), "--jobs", "2"]
    missing = subprocess.run(script + ["--config", "other:"], env=dict(os.environ), capture_output=True, text=True,
                             timeout=300)
    assert missing.returncode == 1 and "has no run of 'other'" in missing.stderr, missing.stderr
    result = subprocess.run(script + ["--config", "flows:", "--out", str(tmp_path / "refs.json")],
                            env=dict(os.environ), capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    curves = {r["name"]: [mean for _, mean in r["curve"]] for r in json.loads((tmp_path / "refs.json").read_text())["runs"]}
    plain, reacting = curves["transferred SAC"], curves["SAC + the flows' reaction"]
    assert len(plain) == len(reacting) == 5
    assert plain[:2] == reacting[:2] and plain[2:] != reacting[2:]   # the same up to +50, then the reaction
    assert "SAC + the flows' reaction" in result.stdout
