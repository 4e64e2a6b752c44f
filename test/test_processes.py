"""Child node processes: own process groups, stopped with their group, never outliving a killed parent."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from ros_helpers import REPO_ROOT, TEST_SESSION_VARIABLE, alive, node_processes_on_domain, ros_env, wait_until
from winflow_common.processes import start_process_group, stop_process_group

SLEEPER = "import time; time.sleep(120)"


def test_a_child_gets_sigterm_when_its_parent_is_killed() -> None:
    parent_code = (
        "import os, sys, time\n"
        "from winflow_common.processes import start_process_group\n"
        f"child = start_process_group([sys.executable, '-c', {SLEEPER!r}], dict(os.environ))\n"
        "print(child.pid, flush=True)\n"
        "time.sleep(120)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_code], env=ros_env(), cwd=REPO_ROOT,
                              stdout=subprocess.PIPE, text=True)
    try:
        child_pid = int(parent.stdout.readline())
        assert alive(child_pid)
        parent.send_signal(signal.SIGKILL)  # no handler, no cleanup: only the kernel can tell the child
        parent.wait(timeout=10)
        wait_until(lambda: not alive(child_pid), timeout=10, what="the orphan to get SIGTERM and exit")
    finally:
        parent.kill()
        parent.wait()
        parent.stdout.close()


def test_stop_process_group_stops_the_whole_group() -> None:
    # The child takes Python's SIGINT handler explicitly: under a shell's background job (nohup ... &)
    # SIGINT arrives ignored, and Python then installs no handler of its own.
    code = ("import signal, subprocess, sys, time; signal.signal(signal.SIGINT, signal.default_int_handler); "
            f"g = subprocess.Popen([sys.executable, '-c', {SLEEPER!r}]); print(g.pid, flush=True); time.sleep(120)")
    read, write = os.pipe()
    process = start_process_group([sys.executable, "-c", code], ros_env(), write)
    os.close(write)
    with os.fdopen(read) as out:
        grandchild = int(out.readline())
    assert os.getpgid(process.pid) == process.pid != os.getpgid(0)  # a group of its own
    assert os.getpgid(grandchild) == process.pid
    started = time.monotonic()
    assert stop_process_group(process, timeout=10) == -signal.SIGINT
    assert time.monotonic() - started < 10  # SIGINT was enough, no SIGKILL
    wait_until(lambda: not alive(grandchild), timeout=10, what="the grandchild to stop with its group")


def test_a_node_process_is_found_by_its_ros_domain_until_it_stops() -> None:
    domain = "231"  # outside the 1..200 of the test modules; a user's run may share it, so only our pid is asserted
    session = os.environ[TEST_SESSION_VARIABLE]
    sim = start_process_group([sys.executable, "-m", "sim_bridge.sim_node"], ros_env({"ROS_DOMAIN_ID": domain}))
    try:
        wait_until(lambda: [pid for pid, _ in node_processes_on_domain(domain, session)] == [sim.pid], timeout=10,
                   what="the sim to be found on its domain")
        assert sim.pid in [pid for pid, _ in node_processes_on_domain(domain)]
        assert sim.pid not in [pid for pid, _ in node_processes_on_domain("232")]
        # The leak check of conftest asks only for its own session's processes: a user's run is left alone.
        assert node_processes_on_domain(domain, "not-this-session") == []
    finally:
        stop_process_group(sim, timeout=10)
    assert sim.pid not in [pid for pid, _ in node_processes_on_domain(domain)]
    assert node_processes_on_domain(domain, session) == []
