"""Test-session setup: DDS on loopback, a ROS domain per test module, a ROS_HOME per test, one torch thread.

Runs before any test module imports rclpy, so every node in this process and every child
process (which inherits os.environ) discovers only peers of its own test module. A node process
still running on a module's domain when the module ends is killed and fails the module: one
leaked sim would otherwise answer every later test.
"""
import itertools
import os
import signal

import pytest

from ros_helpers import TEST_SESSION_VARIABLE, node_processes_on_domain

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# 1..200, apart for parallel test sessions on one machine (from the pid) and for each module.
_domains = itertools.count(os.getpid() % 200)
os.environ["ROS_DOMAIN_ID"] = str(1 + next(_domains) % 200)
# Inherited by every process the tests start: the leak check below kills only those, never a user's run
# (a long benchmark or main job) that happens to use the same domain.
SESSION = str(os.getpid())
os.environ[TEST_SESSION_VARIABLE] = SESSION

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - torch is a hard requirement, only guards collection
    pass


@pytest.fixture(autouse=True, scope="module")
def ros_domain_of_its_own():
    """A fresh ROS domain for the module; no node process it started may outlive it."""
    domain = str(1 + next(_domains) % 200)
    os.environ["ROS_DOMAIN_ID"] = domain
    yield domain
    leaked = node_processes_on_domain(domain, SESSION)
    for pid, _ in leaked:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not leaked, f"node processes outlived their test module on ROS domain {domain}: {leaked}"


@pytest.fixture(autouse=True)
def ros_home_of_its_own(tmp_path_factory, monkeypatch):
    """A fresh ROS_HOME per test: a node started with defaults (the policy's default checkpoint_dir is
    under it) must neither resume from another test's files nor touch the user's ~/.ros."""
    home = tmp_path_factory.mktemp("ros_home")
    monkeypatch.setenv("ROS_HOME", str(home))
    return home
