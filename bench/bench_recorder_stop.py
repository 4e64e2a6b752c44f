"""Seconds from SIGINT to exit of the recorder while a publisher goes on (as in `ros2 launch`).

Run from the repository root (about 15 s per repeat):
  .venv/bin/python bench/bench_recorder_stop.py [--repeats 3] [--repo PATH]

A publisher sends on `learning/episode` every 2 ms; after 300 messages the recorder gets SIGINT and
the publisher keeps going until the recorder has exited. Prints each stop time and how many of the
messages published before the signal are in the bag. `--repo` runs another checkout's recorder
(e.g. a git worktree of the commit before the drain change) with this venv.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def stop_seconds(repo: Path, bag: Path) -> tuple[float, int, int]:
    """(seconds from SIGINT to exit, messages sent before the signal, of them in the bag)."""
    import rclpy
    from rclpy.qos import QoSProfile
    from rosbags.highlevel import AnyReader
    from std_msgs.msg import String

    env = dict(os.environ, PYTHONPATH=str(repo), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    recorder = subprocess.Popen([sys.executable, "-m", "winflow_ros.nodes.recorder_node", "--ros-args", "-p",
                                 f"output:={bag}"], cwd=repo, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
    node = rclpy.create_node("recorder_stop_bench")
    try:
        publisher = node.create_publisher(String, "learning/episode", QoSProfile(depth=1000))
        deadline = time.monotonic() + 60
        while publisher.get_subscription_count() < 1 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        sent, signalled_at = 0, None
        while recorder.poll() is None:
            publisher.publish(String(data=str(sent)))
            sent += 1
            time.sleep(0.002)
            if sent == 300:
                recorder.send_signal(signal.SIGINT)
                signalled_at = time.monotonic()
        seconds = time.monotonic() - signalled_at
    finally:
        node.destroy_node()
    with AnyReader([bag]) as reader:
        recorded = {int(reader.deserialize(raw, c.msgtype).data) for c, _, raw in reader.messages()}
    return seconds, 300, len(recorded & set(range(300)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--repo", type=Path, default=REPO_ROOT, help="checkout whose recorder runs")
    args = parser.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 200))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy

    rclpy.init()
    try:
        with tempfile.TemporaryDirectory() as scratch:
            for repeat in range(args.repeats):
                seconds, before, kept = stop_seconds(args.repo.resolve(), Path(scratch) / f"bag{repeat}")
                print(f"recorder stop {repeat + 1}: {seconds:.2f} s after SIGINT; {kept}/{before} messages "
                      "published before the signal in the bag", flush=True)
    finally:
        rclpy.shutdown()


if __name__ == "__main__":
    main()
