"""Lockstep control steps per second of reacher_sim driven over DDS, beside the bare physics core.

The sim node runs in its own process (lockstep mode); this process publishes a command, waits for
the state with the new stamp, and repeats, as the policy node does. In the same run it times the
bare ReacherPhysics core on the same commands. Prints both rates and their ratio.

    .venv/bin/python bench/bench_sim.py [--steps 3000] [--core-steps 20000]
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO_ROOT), str(REPO_ROOT / "test")]
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(201 + os.getpid() % 30))

from ros_helpers import SimDriver, node_process, ros_node  # noqa: E402

from sim_bridge.physics import ReacherPhysics  # noqa: E402


def commands(count: int) -> list[tuple[float, float]]:
    return [(math.sin(i / 25), math.cos(i / 40)) for i in range(count)]


def core_rate(steps: int) -> float:
    physics = ReacherPhysics(seed=0)
    plan = commands(steps)
    start = time.perf_counter()
    for command in plan:
        physics.step(command)
    return steps / (time.perf_counter() - start)


def node_rate(steps: int, warmup: int) -> tuple[float, float]:
    """(steps per second, median round trip in ms) of lockstep steps over DDS."""
    with node_process("sim_bridge.sim_node", ["--ros-args", "-p", "mode:=lockstep"]), ros_node("bench_sim") as node:
        driver = SimDriver(node)
        driver.wait_for_sim()
        for command in commands(warmup):
            driver.step(command)
        round_trips = []
        start = time.perf_counter()
        for command in commands(steps):
            sent = time.perf_counter()
            driver.step(command)
            round_trips.append(time.perf_counter() - sent)
        elapsed = time.perf_counter() - start
    return steps / elapsed, 1e3 * statistics.median(round_trips)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="timed lockstep steps over DDS")
    parser.add_argument("--warmup", type=int, default=200, help="untimed lockstep steps first")
    parser.add_argument("--core-steps", type=int, default=20000, help="timed steps of the bare core")
    args = parser.parse_args()
    core = core_rate(args.core_steps)
    node, round_trip_ms = node_rate(args.steps, args.warmup)
    print(f"bare ReacherPhysics core:              {core:10.0f} control steps/s ({args.core_steps} steps)")
    print(f"reacher_sim lockstep over DDS:         {node:10.0f} control steps/s ({args.steps} steps, "
          f"median round trip {round_trip_ms:.2f} ms)")
    print(f"ratio node / core:                     {node / core:10.3f}  (core is {core / node:.0f}x faster)")
    print(f"simulated time per wall second (node): {node * ReacherPhysics.control_dt:10.1f}x real time")


if __name__ == "__main__":
    main()
