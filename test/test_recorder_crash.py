"""Nothing lost when the recorder dies: real recorder and sim processes, SIGKILL, real bag files, reindex, full disk.

The recorder (MCAP or sqlite3) records a realtime sim; after RECORD_SECONDS it is killed with
SIGKILL (no handler runs). Every joint_states message published until 2 s before the kill must be
in the bag (at least 90 %), read by rosbags' AnyReader as the bag was left and after `reindex`, and
for MCAP also decoded by the format's own libraries (mcap, mcap-ros2-support).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader

from ros_helpers import node_process, ros_env, ros_node, wait_until
from winflow_ros.analysis import cli
from winflow_ros.bags import bag_format, bag_repair

pytestmark = pytest.mark.ros_graph

RECORD_SECONDS = 10.0  # of recording before the kill (the 40 s run is bench/bench_recorder_crash.py)
LOSS_WINDOW = 2.0  # s before the kill that may be lost
RECORDER = "winflow_ros.nodes.recorder_node"
SIM = "sim_bridge.sim_node"


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _bag_stamps(bag: Path) -> list[int]:
    """joint_states stamps in the bag, read with rosbags' AnyReader."""
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == "/joint_states"]
        return [_stamp_ns(reader.deserialize(raw, c.msgtype).header) for c, _, raw in reader.messages(connections)]


def _mcap_stamps(path: Path) -> list[int]:
    """joint_states stamps decoded by the mcap library with mcap-ros2-support (no rosbags)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        return [_stamp_ns(message.header) for _, channel, _, message in reader.iter_decoded_messages()
                if channel.topic == "/joint_states"]


def _matched(executor, client) -> dict:
    """The recorder's ~/matched_publishers answer."""
    import json

    from std_srvs.srv import Trigger

    from winflow_common.graph import call_service

    return json.loads(call_service(client, Trigger.Request(), lambda s: _spin(executor, s)).message)


def _spin(executor, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)


def _record_and_kill(tmp_path: Path, storage: str) -> tuple[Path, list[tuple[float, int]], float]:
    """Recorder + realtime sim as processes; SIGKILL the recorder after RECORD_SECONDS. Returns the bag, the
    (wall time, stamp) of every joint_states this test received, and the wall time of the kill."""
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    bag = tmp_path / "bag"
    seen: list[tuple[float, int]] = []
    with ros_node(f"crash_probe_{storage}") as node:
        executor = SingleThreadedExecutor(context=node.context)
        executor.add_node(node)
        node.create_subscription(JointState, "joint_states", lambda m: seen.append((time.time(), _stamp_ns(m.header))),
                                 100)
        matched = node.create_client(Trigger, "/recorder/matched_publishers")
        with node_process(RECORDER, ["--ros-args", "-p", f"output:={bag}", "-p", f"storage:={storage}"],
                          log_path=tmp_path / "recorder.log") as recorder, \
                node_process(SIM, ["--ros-args", "-p", "mode:=realtime"], log_path=tmp_path / "sim.log") as sim:
            wait_until(lambda: _matched(executor, matched).get("/joint_states", 0) > 0 and bool(seen), 60,
                       lambda: _spin(executor, 0.1), "the recorder and this probe to hear the sim")
            started = time.time()
            while time.time() - started < RECORD_SECONDS:
                _spin(executor, 0.05)
            os.killpg(recorder.pid, signal.SIGKILL)
            killed_at = time.time()
            assert recorder.wait(timeout=10) == -signal.SIGKILL
            assert sim.poll() is None
            return bag, [(t, s) for t, s in seen if t >= started], killed_at


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_recorder_killed_keeps_all_but_the_last_seconds(tmp_path: Path, storage: str) -> None:
    bag, seen, killed_at = _record_and_kill(tmp_path, storage)
    wanted = {stamp for t, stamp in seen if t <= killed_at - LOSS_WINDOW}
    assert len(wanted) > 40 * (RECORD_SECONDS - LOSS_WINDOW)  # the sim ran near its 50 Hz

    copy = tmp_path / "reindexed"
    shutil.copytree(bag, copy)
    (copy / "metadata.yaml").unlink()  # as if killed before the first flush of the metadata
    result = subprocess.run([sys.executable, "-m", "winflow_ros.bags.bag_repair", str(copy)], env=ros_env(),
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "recovered" in result.stdout and "/joint_states" in result.stdout
    reindexed = set(_bag_stamps(copy))
    assert len(wanted & reindexed) >= 0.9 * len(wanted), (len(wanted & reindexed), len(wanted))
    # As left (no reindex): metadata.yaml and the storage file are kept current. Only a kill in the middle of
    # a flush (a few ms of each second) leaves an MCAP tail or a half-done sqlite3 commit that needs the reindex.
    mid_flush = storage == "mcap" and bag_repair.needs_repair(bag)
    try:
        as_left = set(_bag_stamps(bag))
    except Exception:  # noqa: BLE001 - only after a kill in the middle of a flush
        assert mid_flush or storage == "sqlite3"
    else:
        assert as_left == reindexed
    if storage == "mcap":
        (mcap,) = copy.glob("*.mcap")
        assert set(_mcap_stamps(mcap)) == reindexed


def _kill_writer_mid_flush(bag: Path, storage: str) -> int:
    """A real writer process, SIGKILLed while it writes: returns how many messages it had flushed last."""
    script = (
        "import os, signal, sys, time\n"
        "from rosbags.typesys import Stores, get_typestore\n"
        "from winflow_ros.bags.bag_writer import CrashSafeWriter\n"
        "store = get_typestore(Stores.ROS2_JAZZY)\n"
        "writer = CrashSafeWriter(sys.argv[1], sys.argv[2], flush_period=0.05)\n"
        "writer.open()\n"
        "string = 'std_msgs/msg/String'\n"
        "connection = writer.add_connection('/learning/episode', string, typestore=store)\n"
        "for i in range(3000):\n"
        "    writer.write(connection, time.time_ns(), store.serialize_cdr(store.types[string](data='x' * 300), string))\n"
        "print(writer.flushed_message_count, flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n")
    result = subprocess.run([sys.executable, "-c", script, str(bag), storage], env=ros_env(), capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == -signal.SIGKILL, result.stderr
    return int(result.stdout)


def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_reindex_recovers_every_complete_chunk_or_row(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / "bag"
    flushed = _kill_writer_mid_flush(bag, storage)
    (storage_path,) = [p for p in bag.iterdir() if p.suffix in (".mcap", ".db3")]
    (bag / "metadata.yaml").unlink()
    if storage == "mcap":  # a kill in the middle of a flush: half a chunk where the footer was
        with storage_path.open("r+b") as stream:
            end = stream.seek(0, os.SEEK_END)
            stream.truncate(end - len(bag_format.MCAP_TAIL))
            stream.write(b"\x06" + (5000).to_bytes(8, "little") + b"\x00" * 300)
    else:  # an open transaction in the journal, as a kill leaves it
        assert Path(f"{storage_path}-journal").exists()
    before = _digest(bag)
    with pytest.raises(Exception):
        _bag_stamps(bag)

    recovery = bag_repair.reindex(bag, tmp_path / "copy")  # into a copy: the bag is not touched
    assert _digest(bag) == before
    assert recovery.message_count == flushed and not recovery.closed
    assert (recovery.dropped_bytes > 300) if storage == "mcap" else recovery.rolled_back
    with AnyReader([tmp_path / "copy"]) as reader:
        assert sum(1 for _ in reader.messages()) == flushed

    result = subprocess.run([sys.executable, "-m", "winflow_ros.bags.bag_repair", str(bag)], env=ros_env(),
                            capture_output=True, text=True, timeout=60)  # in place, as `ros2 bag reindex`
    assert result.returncode == 0, result.stderr
    assert f"recovered {flushed} messages on 1 topics" in result.stdout
    with AnyReader([bag]) as reader:
        assert sum(1 for _ in reader.messages()) == flushed
        assert {c.topic: c.msgcount for c in reader.connections} == {"/learning/episode": flushed}


def test_reindex_refuses_what_it_cannot_recover(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "empty.mcap").write_bytes(b"")
    for bag, reason in [(tmp_path / "nowhere", "no such bag"), (empty, "empty file")]:
        result = subprocess.run([sys.executable, "-m", "winflow_ros.bags.bag_repair", str(bag)], env=ros_env(),
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and reason in result.stderr and "Traceback" not in result.stderr
    assert not (empty / "metadata.yaml").exists()


def test_analyze_repairs_a_bag_without_metadata_into_its_output(tmp_path: Path) -> None:
    """A bag of episode records whose writer was killed: analyze reports from what it recovers, the bag stays."""
    import json

    script = (
        "import json, os, signal, sys, time\n"
        "from rosbags.typesys import Stores, get_typestore\n"
        "from winflow_ros.bags.bag_writer import CrashSafeWriter\n"
        "store = get_typestore(Stores.ROS2_JAZZY)\n"
        "string = 'std_msgs/msg/String'\n"
        "writer = CrashSafeWriter(sys.argv[1], 'mcap', flush_period=0.05)\n"
        "writer.open()\n"
        "connection = writer.add_connection('/learning/episode', string, typestore=store)\n"
        "for i in range(1, 41):\n"
        "    record = {'episode': i, 'env_steps': 50 * i, 'return': -20.0 + i / 4, 'phase': 'dual', 'sim_time': i * 1.02}\n"
        "    writer.write(connection, time.time_ns(), store.serialize_cdr(store.types[string](data=json.dumps(record)), string))\n"
        "    time.sleep(0.01)\n"
        "writer.flush()\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n")
    bag = tmp_path / "bag"
    assert subprocess.run([sys.executable, "-c", script, str(bag)], env=ros_env(), timeout=60).returncode == -9
    (bag / "metadata.yaml").unlink()
    before = _digest(bag)
    out = tmp_path / "report"
    assert cli.main([str(bag), "--out", str(out)]) == 0
    assert _digest(bag) == before
    report = (out / cli.REPORT_MD).read_text()
    assert "- episodes: 40, env steps: 2000" in report
    assert "recovered from an unclosed bag" in report and "recovered 40 messages" in report
    assert json.loads((out / cli.SUMMARY_JSON).read_text())["steps"] == 2000
    assert (out / "recovered_bag" / "metadata.yaml").exists()


FSIZE_LIMIT = 2_000_000  # bytes: the recorder's file-size limit (RLIMIT_FSIZE), as a full disk


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_full_disk_stops_the_recording_cleanly(tmp_path: Path, storage: str) -> None:
    """The recorder runs under a file-size limit and is flooded with large records: it logs the error, keeps its
    bag readable, stays up while the sim goes on, and exits with code 1 when stopped."""
    import rclpy.qos
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    bag, log_path = tmp_path / "bag", tmp_path / "recorder.log"
    limited = ("import os, resource, sys\n"
               f"resource.setrlimit(resource.RLIMIT_FSIZE, ({FSIZE_LIMIT}, {FSIZE_LIMIT}))\n"
               f"os.execv(sys.executable, [sys.executable, '-m', '{RECORDER}', *sys.argv[1:]])\n")
    joint_states: list[float] = []
    with ros_node(f"full_disk_{storage}") as node:
        from rclpy.executors import SingleThreadedExecutor

        executor = SingleThreadedExecutor(context=node.context)
        executor.add_node(node)
        spin = lambda: executor.spin_once(timeout_sec=0.02)  # noqa: E731
        node.create_subscription(JointState, "joint_states", lambda m: joint_states.append(time.time()), 100)
        records = node.create_publisher(String, "learning/episode", rclpy.qos.QoSProfile(depth=100))
        log = log_path.open("wb")
        from winflow_common.processes import start_process_group, stop_process_group

        recorder = start_process_group([sys.executable, "-c", limited, "--ros-args", "-p", f"output:={bag}",
                                        "-p", f"storage:={storage}"], ros_env(), log)
        try:
            with node_process(SIM, ["--ros-args", "-p", "mode:=realtime"], log_path=tmp_path / "sim.log"):
                wait_until(lambda: records.get_subscription_count() > 0 and bool(joint_states), 60, spin,
                           "the recorder and the sim")
                payload = "y" * 10_000  # every 20 ms: 0.5 MB/s, the limit is reached after a few flushes
                deadline = time.monotonic() + 30
                while "recording stopped" not in log_path.read_text(errors="replace"):
                    assert time.monotonic() < deadline, log_path.read_text(errors="replace")[-3000:]
                    records.publish(String(data=payload))
                    spin()
                    time.sleep(0.02)
                failed_at = time.time()
                for _ in range(100):
                    spin()
                    time.sleep(0.01)
                assert recorder.poll() is None  # the recorder stays up ...
                assert max(joint_states) > failed_at + 0.5  # ... and the sim goes on
                code = stop_process_group(recorder, 15.0)
        finally:
            stop_process_group(recorder, 5.0)
            log.close()
    text = log_path.read_text(errors="replace")
    assert code == 1, text[-3000:]
    assert "Traceback" not in text
    assert "file-size limit" in text and "the bag is kept as at the last flush" in text
    assert not bag_repair.needs_repair(bag)  # readable as it is
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert sum(1 for _ in reader.messages()) == sum(counts.values())
    assert counts["/learning/episode"] > 5 and counts["/joint_states"] > 0
    assert sum(p.stat().st_size for p in bag.iterdir()) < 3 * FSIZE_LIMIT
