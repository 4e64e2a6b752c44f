"""What a recorder killed with SIGKILL leaves: the share of joint_states published until 2 s before the kill in its bag.

Run from the repository root (about 50 s per storage and repeat at the default 40 s):
  .venv/bin/python bench/bench_recorder_crash.py [--seconds 40] [--repeats 1] [--storage mcap sqlite3] [--repo PATH]

The recorder and a realtime sim (50 Hz) run as processes; a probe node subscribes joint_states
too. After `--seconds` of recording the recorder gets SIGKILL. Printed per run: joint_states the
probe received until 2 s before the kill, the share of them in the bag as it was left (rosbags'
AnyReader), after `reindex` (into a copy, metadata.yaml rebuilt from the storage file), and for
MCAP as decoded by the mcap library with mcap-ros2-support; and how old the newest message in
the bag was at the kill. `--repo` runs another checkout's recorder (e.g. `git archive HEAD` of the
commit before the crash-safe writer) with this venv; reindex is always this checkout's.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from winflow_common.processes import start_process_group, stop_process_group  # noqa: E402

LOSS_WINDOW = 2.0  # s before the kill that may be lost


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def bag_stamps(bag: Path) -> tuple[set[int], int | None, str]:
    """joint_states stamps rosbags reads from a bag, the newest receive time (ns), or the error."""
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([bag]) as reader:
            connections = [c for c in reader.connections if c.topic == "/joint_states"]
            stamps, newest = set(), None
            for c, timestamp, raw in reader.messages(connections):
                stamps.add(_stamp_ns(reader.deserialize(raw, c.msgtype).header))
                newest = timestamp if newest is None else max(newest, timestamp)
            return stamps, newest, ""
    except Exception as error:  # noqa: BLE001 - an unreadable bag is a result here
        return set(), None, f"{type(error).__name__}: {str(error)[:80]}"


def mcap_stamps(bag: Path) -> set[int]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    stamps = set()
    for path in bag.glob("*.mcap"):
        try:
            with path.open("rb") as stream:
                for _, channel, _, message in make_reader(
                        stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                    if channel.topic == "/joint_states":
                        stamps.add(_stamp_ns(message.header))
        except Exception:  # noqa: BLE001 - what it read before the error counts
            pass
    return stamps


def one_run(repo: Path, storage: str, seconds: float, work: Path, domain: int) -> dict:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    bag = work / f"bag_{storage}"
    env = dict(os.environ, PYTHONPATH=str(repo), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("crash_bench_probe", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    seen: list[tuple[float, int]] = []
    node.create_subscription(JointState, "joint_states", lambda m: seen.append((time.time(), _stamp_ns(m.header))), 100)
    logs = [open(work / f"{name}_{storage}.log", "wb") for name in ("recorder", "sim")]
    recorder = subprocess.Popen([sys.executable, "-m", "winflow_ros.nodes.recorder_node", "--ros-args", "-p",
                                 f"output:={bag}", "-p", f"storage:={storage}"], cwd=repo, env=env, stdout=logs[0],
                                stderr=subprocess.STDOUT, start_new_session=True)  # cwd: -m imports from there
    sim = None
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(
                info.node_name == "recorder" for info in node.get_subscriptions_info_by_topic("/joint_states")):
            executor.spin_once(timeout_sec=0.1)  # the recorder subscribes at start-up
        sim = start_process_group([sys.executable, "-m", "sim_bridge.sim_node", "--ros-args", "-p", "mode:=realtime"],
                                  dict(env, PYTHONPATH=str(REPO_ROOT)), logs[1])
        while not seen and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        started = time.time() + 1.0  # the recorder's subscription matches the sim within a moment
        while time.time() - started < seconds:
            executor.spin_once(timeout_sec=0.05)
        os.killpg(recorder.pid, signal.SIGKILL)
        killed_at = time.time()
        recorder.wait(timeout=10)
    finally:
        if sim is not None:
            stop_process_group(sim, 10.0)
        stop_process_group(recorder, 5.0)
        for log in logs:
            log.close()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    wanted = {stamp for t, stamp in seen if started <= t <= killed_at - LOSS_WINDOW}
    as_left, newest, error = bag_stamps(bag)
    copy = work / f"reindexed_{storage}"
    result = subprocess.run([sys.executable, "-m", "winflow_ros.bags.bag_repair", str(bag), "--out", str(copy)],
                            env=dict(env, PYTHONPATH=str(REPO_ROOT)), capture_output=True, text=True, timeout=120)
    reindexed = bag_stamps(copy)[0] if result.returncode == 0 else set()
    files = {p.name: p.stat().st_size for p in bag.iterdir()} if bag.exists() else {}
    return {
        "storage": storage, "seconds": seconds, "wanted": len(wanted),
        "as_left": len(wanted & as_left) / max(1, len(wanted)), "as_left_error": error,
        "reindexed": len(wanted & reindexed) / max(1, len(wanted)),
        "reindex": (result.stdout or result.stderr).strip()[:160],
        "mcap_lib": len(wanted & mcap_stamps(bag)) / max(1, len(wanted)) if storage == "mcap" else None,
        "newest_age_s": None if newest is None else killed_at - newest * 1e-9,
        "files": files,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=40.0)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--storage", nargs="+", default=["mcap", "sqlite3"], choices=["mcap", "sqlite3"])
    parser.add_argument("--repo", type=Path, default=REPO_ROOT, help="checkout whose recorder runs")
    parser.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "222")))
    args = parser.parse_args()
    rows = []
    for repeat in range(args.repeats):
        for storage in args.storage:
            work = Path(tempfile.mkdtemp(prefix="recorder_crash_"))
            try:
                row = one_run(args.repo.resolve(), storage, args.seconds, work, args.domain_id)
            finally:
                shutil.rmtree(work, ignore_errors=True)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"recorder {args.repo}: SIGKILL after {args.seconds:.0f} s of a realtime sim; share of the joint_states "
          f"published until {LOSS_WINDOW:.0f} s before the kill that are in the bag")
    print("| storage | joint_states until kill - 2 s | as left (AnyReader) | after reindex | mcap-ros2-support "
          "| newest message at the kill |")
    print("| --- | --- | --- | --- | --- | --- |")
    for row in rows:
        mcap = "-" if row["mcap_lib"] is None else f"{row['mcap_lib']:.1%}"
        age = "-" if row["newest_age_s"] is None else f"{row['newest_age_s']:.2f} s old"
        left = f"{row['as_left']:.1%}" + (f" ({row['as_left_error']})" if row["as_left_error"] else "")
        print(f"| {row['storage']} | {row['wanted']} | {left} | {row['reindexed']:.1%} | {mcap} | {age} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
