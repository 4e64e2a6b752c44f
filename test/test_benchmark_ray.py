"""A sweep through --ray-address on a real local Ray head gives the same results as the local pool.

The head runs on loopback only: RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 keeps Ray from replacing
127.0.0.1 by the machine's network address (a single-node cluster; every port binds 127.0.0.1).
It is started as `ray start --head --block` in a process group of its own and stopped by
signalling that group, so only the Ray processes this test started are stopped.
"""
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from winflow_ros.benchmark.results import records_from_csv

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).parent / "ray"
SWEEP = [
    "--methods", "winflownets", "sac", "--conditions", "actuator_damage", "--seeds", "0",
    "--steps", "100", "--fault-steps", "100", "--eval-every", "50", "--eval-episodes", "2",
    "--set", "warmup_steps=50", "candidate_actions=64", "flow_actions=8", "flow_batch_episodes=2",
]
RUN_IDS = ("winflownets__actuator_damage__s0", "sac__actuator_damage__s0")


def loopback_env() -> dict[str, str]:
    return {
        **os.environ,
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
    }


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def stop_group(process: subprocess.Popen) -> None:
    """SIGTERM to the head's process group, SIGKILL to what is left after a grace period."""
    try:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=5)
    except ProcessLookupError:
        return
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait(timeout=10)


@pytest.fixture(scope="module")
def ray_head():
    port = free_port()
    temp_dir = tempfile.mkdtemp(prefix="rayb", dir="/tmp")  # short: Ray's socket paths must fit 107 chars
    log = open(Path(temp_dir) / "head.log", "w+")
    head = subprocess.Popen(
        [str(RAY), "start", "--head", "--block", "--num-cpus", "2", "--port", str(port),
         "--node-ip-address", "127.0.0.1", "--include-dashboard", "false", "--disable-usage-stats",
         "--temp-dir", temp_dir],
        env=loopback_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in Path(log.name).read_text():
            assert head.poll() is None, f"ray start exited: {Path(log.name).read_text()}"
            assert time.monotonic() < deadline, f"ray start did not come up: {Path(log.name).read_text()}"
            time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        stop_group(head)
        log.close()
        subprocess.run(["rm", "-rf", temp_dir], check=False)


def run_benchmark(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "winflow_ros.benchmark", *args],
        cwd=REPO, env=loopback_env(), capture_output=True, text=True, timeout=300,
    )


def comparable(out: Path, run_id: str) -> tuple[list[dict], dict]:
    records = [
        {key: value for key, value in record.items() if key != "wall_time_s"}
        for record in records_from_csv((out / "runs" / f"{run_id}.csv").read_text())
    ]
    summary = json.loads((out / "runs" / f"{run_id}.json").read_text())
    return records, {key: summary[key] for key in ("spec", "metrics", "normal_phase_metrics", "method_config", "env_steps")}


def test_a_ray_sweep_gives_the_results_of_a_local_sweep(ray_head, tmp_path):
    on_ray = run_benchmark(*SWEEP, "--ray-address", ray_head, "--out", str(tmp_path / "ray"))
    assert on_ray.returncode == 0, on_ray.stdout + on_ray.stderr
    assert f"running on Ray cluster {ray_head}" in on_ray.stdout
    assert "(execute_chain pid=" in on_ray.stdout  # progress lines forwarded from the Ray workers
    local = run_benchmark(*SWEEP, "--workers", "2", "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stdout + local.stderr
    for run_id in RUN_IDS:
        assert comparable(tmp_path / "ray", run_id) == comparable(tmp_path / "local", run_id)
    assert (tmp_path / "ray" / "report" / "report.md").is_file()
