"""bench/bench_learning.py as a user runs it: a killed comparison leaves no run training."""
from __future__ import annotations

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
