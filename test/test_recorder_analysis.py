"""Recorder (real rclpy publishers -> real rosbag2 files) and analysis (bag -> PNG + markdown, errors)."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from ros_helpers import node_process, ros_env, stop_process, wait_until
from winflow_common.graph import EpisodeRecord, FaultEventRecord
from winflow_ros.analysis import cli, learning_curve
from winflow_ros.analysis.bag_reader import read_bag
from winflow_ros.analysis.records import RunLog
from winflow_ros.analysis.report import markdown
from winflow_ros.analysis.summary import summarize
from winflow_ros.analysis.timeline import evaluation_rounds
from winflow_ros.nodes.recorder_node import DEFAULT_TOPICS

pytestmark = pytest.mark.ros_graph

REPO = Path(__file__).resolve().parents[1]
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
STRING = "std_msgs/msg/String"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _episode(index: int, ret: float, phase: str, wall_time: float | None = None, evaluation: bool = False) -> str:
    """A learning/episode record as the policy node writes it (without wall_time: the bag time counts)."""
    record = {"episode": index, "env_steps": 50 * index, "return": ret, "phase": phase, "evaluation": evaluation,
              "losses": {"flow_loss": None if evaluation else 1.5, "retrieval_loss": None},
              "buffer_size": 50 * index, "sim_time": 1.02 * index}
    return json.dumps(record if wall_time is None else {**record, "wall_time": wall_time})


def _fault(name: str, wall_time: float, settings: dict | None = None, sim_time: float | None = None) -> str:
    """A fault_events record; its sim time by default that of its wall time in the designed runs (episode i
    ends at wall time 1000 + i, sim time 1.02 i)."""
    sim_time = max(0.0, 1.02 * (wall_time - 1000.0)) if sim_time is None else sim_time
    return json.dumps({"fault": name, "settings": settings or {}, "sim_time": sim_time,
                       "sim_step": round(sim_time / 0.02), "wall_time": wall_time})


def write_bag(path: Path, storage: StoragePlugin, records: list[tuple[str, float, str]]) -> Path:
    """A rosbag2 bag of String records (topic, wall time s, JSON), written with rosbags, not the recorder."""
    writer = Writer(path, version=9, storage_plugin=storage)
    writer.open()
    connections = {}
    for topic, stamp, text in records:
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, STRING, typestore=TYPESTORE)
        data = TYPESTORE.serialize_cdr(TYPESTORE.types[STRING](data=text), STRING)
        writer.write(connections[topic], int(stamp * 1e9), data)
    writer.close()
    return path


LEVELS = {"actuator_damage": -10.0, "reduced_rom": -10.0}  # the designed runs' fresh-learner levels


def _detection(env_step: int, wall_time: float, kind: str = "change", changed_share: float | None = None) -> str:
    record = {"kind": kind, "env_step": env_step, "change_step": env_step - 100, "signal": 0.05,
              "baseline": 0.006, "statistic": 8.5, "reacting_until": env_step + 5000, "wall_time": wall_time}
    return json.dumps(record if changed_share is None else {**record, "changed_share": changed_share, "flow_reset": "last",
                                                            "authority": 0.25})


def designed_run() -> list[tuple[str, float, str]]:
    """100 episodes, one per second: warm-up to ep 20 (-40), dual (-10); damage after ep 50 (-25 for 10
    episodes, back to -10; detected after ep 53); reduced_rom after ep 80 (-30 to the end: never recovers;
    not detected). One false alarm after ep 30."""
    t0 = 1000.0
    records = [("/fault_events", t0, _fault("none", t0))]
    for i in range(1, 101):
        ret = -40.0 if i <= 20 else -25.0 if 50 < i <= 60 else -30.0 if i > 80 else -10.0
        records.append(("/learning/episode", t0 + i, _episode(i, ret, "warmup" if i <= 20 else "dual")))
        if i in (30, 53):  # the false alarm as a record from before changed_share, the damage with it (and a reset)
            records.append(("/learning/adaptation", t0 + i + 0.1,
                            _detection(50 * i, t0 + i + 0.1, changed_share=0.9 if i == 53 else None)))
        if i == 50:
            records.append(("/fault_events", t0 + i + 0.5, _fault("actuator_damage", t0 + i + 0.5, {"scale": 0.25})))
        if i == 80:
            records.append(("/fault_events", t0 + i + 0.5, _fault("reduced_rom", t0 + i + 0.5)))
    records.append(("/learning/episode", t0 + 100.5, "{not json"))
    return records


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_analysis_of_a_designed_run(tmp_path: Path, storage: StoragePlugin) -> None:
    bag = write_bag(tmp_path / "bag", storage, designed_run())
    png, report, summary = cli.analyze(bag, tmp_path / "report", window=10, tolerance=0.1, reference_levels=LEVELS)

    assert summary.phases == [("warmup", 0, 1000), ("dual", 1000, 5000)]
    damage, rom = summary.faults
    assert (damage.event.fault, damage.env_steps) == ("actuator_damage", 2500)  # the last episode before it
    assert damage.pre_mean == pytest.approx(-10.0) and damage.pre_count == 10
    assert damage.post_first_mean == pytest.approx(-25.0)
    # The reference -10 is above zero torque (-11.8): recovered at -10 - 0.1 x 1.8, never by falling to zero torque.
    assert (damage.reference, damage.reference_kind, damage.threshold) == (-10.0, "fresh learner", pytest.approx(-10.18))
    assert (damage.detection_step, damage.detection_delay, rom.detection_delay) == (2650, 150, None)
    assert summary.false_alarms == 1
    # Window of 10 post-switch episodes clear of the -25 ones first at episode 70: 3500 - 2500 steps.
    assert damage.steps_to_recover == 1000
    assert (rom.event.fault, rom.env_steps, rom.steps_to_recover) == ("reduced_rom", 4000, None)
    assert rom.post_count == 20 and rom.segment_last_mean == pytest.approx(-30.0)
    assert (summary.final_mean, summary.final_count) == (pytest.approx(-30.0), 20)

    assert png.read_bytes().startswith(PNG_MAGIC) and png.stat().st_size > 10_000
    text = report.read_text()
    assert ("| 1 | actuator_damage (scale=0.25) | 2500 | 150 | -10.00 ± 0.00 (n=10) | -25.00 (n=10) | -10.00 (n=10) "
            "| -10.00 (fresh learner) | -10.18 | 1000 |") in text
    assert ("| 2 | reduced_rom | 4000 | not detected | -10.00 ± 0.00 (n=10) | -30.00 (n=10) | -30.00 (n=10) "
            "| -10.00 (fresh learner) | -10.18 | not recovered (20 episodes") in text
    assert "Detections before the first switch (false alarms): 1; all detections: change at 1500, change at 2650." in text
    assert "skipped malformed records: 1" in text
    assert "**-30.00 ± 0.00**" in text
    assert summary.series == "training" and "the bag has no evaluation episodes" in text

    record = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert record == {
        "series": "training", "steps": 5000, "fault": "actuator_damage", "fault_step": 2500,
        "pre_fault_return": -10.0, "post_fault_return": -10.0, "post_fault_first_return": -25.0,
        "steps_to_recover": 1000, "recovery_threshold": pytest.approx(-10.18), "recovery_reference": -10.0,
        "detection_step": 2650, "detection_delay": 150, "false_alarms": 1,
        "detections": [{"kind": "change", "env_step": 1500, "changed_share": None, "flow_reset": "none",
                        "authority": None},
                       {"kind": "change", "env_step": 2650, "changed_share": 0.9, "flow_reset": "last",
                        "authority": 0.25}],
        "final_performance": -30.0,
        "final_performance_std": 0.0, "pre_fault_sampled_return": -10.0, "final_sampled_return": -30.0, "window": 10,
        "act_only_episodes": 0, "restarts": 0,
    }


def test_analysis_prefers_the_evaluation_episodes(tmp_path: Path) -> None:
    """Training returns stay at the exploration level (-40); the evaluation episodes (one after every second
    dual episode) show the fault: -10 before, -25 for the evaluations at episodes 52-60, then -10 again."""
    t0 = 1000.0
    records = [("/fault_events", t0, _fault("none", t0))]
    for i in range(1, 101):
        records.append(("/learning/episode", t0 + i, _episode(i, -40.0, "warmup" if i <= 20 else "dual")))
        if i > 20 and i % 2 == 0:
            ret = -25.0 if 50 < i <= 60 else -10.0
            records.append(("/learning/episode", t0 + i + 0.2, _episode(i, ret, "dual", evaluation=True)))
        if i == 50:
            records.append(("/fault_events", t0 + i + 0.5, _fault("actuator_damage", t0 + i + 0.5)))
    bag = write_bag(tmp_path / "bag", StoragePlugin.MCAP, records)
    png, report, summary = cli.analyze(bag, tmp_path / "report", window=5, tolerance=0.1, final_episodes=10,
                                            reference_levels=LEVELS)

    run = read_bag(bag)
    assert (len(run.training_episodes), len(run.evaluation_episodes)) == (100, 40)
    assert summary.series == "evaluation"
    assert summary.phases == [("warmup", 0, 1000), ("dual", 1000, 5000)]
    (damage,) = summary.faults
    assert damage.env_steps == 2500  # the training episode that ended last before the switch
    assert (damage.pre_mean, damage.pre_count, damage.post_first_mean) == (pytest.approx(-10.0), 5,
                                                                           pytest.approx(-25.0))
    # 5 evaluations clear of the -25 ones first at the one after episode 70: 3500 - 2500 steps.
    assert damage.steps_to_recover == 1000
    assert (summary.final_mean, summary.final_count) == (pytest.approx(-10.0), 10)
    # From the training series the fault would be invisible (-40 throughout, "recovered" at once).
    training_only = RunLog(bag=run.bag, episodes=run.training_episodes, fault_events=run.fault_events,
                                    skipped_records=0)
    training_summary = summarize(training_only, window=5, tolerance=0.1, final_episodes=10,
                                          reference_levels={"actuator_damage": -40.0})
    assert training_summary.series == "training" and training_summary.final_mean == pytest.approx(-40.0)
    # (-40 is below zero torque: there the threshold is -40 - 0.1 x 40.)
    assert training_summary.faults[0].steps_to_recover == 2750 - 2500

    text = report.read_text()
    assert "- episodes: 100, env steps: 5000, evaluation episodes: 40" in text
    assert "computed from the evaluation episodes (argmax of F" in text
    assert ("| 1 | actuator_damage | 2500 | not detected | -10.00 ± 0.00 (n=5) | -25.00 (n=5) | -10.00 (n=5) "
            "| -10.00 (fresh learner) | -10.18 | 1000 |") in text
    assert "Mean return of the last 10 evaluation episodes: **-10.00 ± 0.00**" in text
    assert png.read_bytes().startswith(PNG_MAGIC)
    # The evaluation series is drawn: the curve differs from the one of the training episodes alone.
    learning_curve.plot(training_only, training_summary, tmp_path / "training_only.png")
    assert png.read_bytes() != (tmp_path / "training_only.png").read_bytes()


def test_evaluation_rounds_are_one_point_each(tmp_path: Path) -> None:
    """Rounds of 5 fixed-target evaluation episodes after every 10 dual episodes: a round's mean is one point,
    the window (10 episodes) and the final performance (20 episodes) count rounds (2 and 4)."""
    t0, records, index = 1000.0, [("/fault_events", 1000.0, _fault("none", 1000.0))], 0
    for i in range(1, 121):
        records.append(("/learning/episode", t0 + i, _episode(i, -40.0, "warmup" if i <= 20 else "dual")))
        if i > 20 and i % 10 == 0:
            level = -12.0 if 60 < i <= 80 else -8.0  # the damage costs the next two rounds
            for k in range(5):
                record = json.loads(_episode(i, level + (k - 2), "dual", evaluation=True))
                record.update(evaluation_round=i // 10 - 2, evaluation_index=k)
                records.append(("/learning/episode", t0 + i + 0.1 * (k + 1), json.dumps(record)))
        if i == 60:
            records.append(("/fault_events", t0 + i + 0.7, _fault("actuator_damage", t0 + i + 0.7)))
    bag = write_bag(tmp_path / "bag", StoragePlugin.MCAP, records)
    png, report, summary = cli.analyze(bag, tmp_path / "report", window=10, final_episodes=20,
                                            reference_levels={"actuator_damage": -8.0})
    rounds = evaluation_rounds(read_bag(bag).evaluation_episodes)
    assert [r.env_steps for r in rounds] == [50 * i for i in range(30, 121, 10)]
    assert rounds[0].ret == pytest.approx(-8.0) and rounds[0].spread == pytest.approx(2 ** 0.5)
    assert (summary.unit, summary.window, summary.final_count) == ("rounds", 2, 4)
    (damage,) = summary.faults
    assert (damage.pre_mean, damage.post_first_mean, damage.pre_count) == (pytest.approx(-8.0), pytest.approx(-12.0), 2)
    # Threshold -8 - 0.1 x (-8 + 11.8) = -8.38: the windows of 2 rounds clear it from the round at episode 100 on.
    assert damage.steps_to_recover == 5000 - 3000
    assert "return before (last 2 rounds, mean ± std)" in report.read_text()
    assert png.read_bytes().startswith(PNG_MAGIC)


def test_restarts_and_act_only_episodes(tmp_path: Path) -> None:
    """A policy resumed from an older checkpoint, then run with training off, then restarted afresh: the
    env-step axis stays monotone, act-only episodes are no training, and the report names each restart."""
    t0, records = 1000.0, []

    def add(counter: int, ret: float, phase: str, training: bool = True) -> None:
        record = json.loads(_episode(counter // 50, ret, phase))
        record.update(env_steps=counter, training=training)
        records.append(("/learning/episode", t0 + len(records), json.dumps(record)))

    for i in range(1, 41):                 # first run: 2000 steps, warm-up to 500
        add(50 * i, -40.0 if i <= 10 else -12.0, "warmup" if i <= 10 else "dual")
    for i in range(31, 41):                # killed at 2000, resumed from its checkpoint at 1500
        add(50 * i, -8.0, "dual")
    for i in range(40, 41):                # killed at 2000 again, resumed from its checkpoint at 1950
        add(50 * i, -8.0, "dual")
    for _ in range(5):                     # training off: counters frozen at 2000
        add(2000, -5.0, "dual", training=False)
    for i in range(1, 11):                 # restarted without its checkpoint: a fresh agent
        add(50 * i, -40.0, "warmup")
    png, report, summary = cli.analyze(write_bag(tmp_path / "bag", StoragePlugin.MCAP, records),
                                            tmp_path / "report", final_episodes=20)
    run = read_bag(tmp_path / "bag")
    steps = [e.env_steps for e in run.training_episodes]
    assert steps == sorted(steps) and steps[-1] == 3050 and len(steps) == 61
    # The second restart repeats the counter (2000 again): a training episode never does, so it is one.
    assert [(r.env_steps, r.from_agent_steps, r.to_agent_steps) for r in run.restarts] == [
        (2000, 2000, 1500), (2500, 2000, 1950), (2550, 2000, 0)]
    assert [e.env_steps for e in run.act_only_episodes] == [2550] * 5
    assert summary.phases == [("warmup", 0, 500), ("dual", 500, 2550), ("warmup", 2550, 3050)]
    # Final performance of the learned policy: dual-phase training episodes (the act-only ones are not in it).
    assert (summary.final_mean, summary.final_count) == (pytest.approx((9 * -12.0 + 11 * -8.0) / 20), 20)
    text = report.read_text()
    assert "act-only episodes (training off: argmax of F, nothing stored, not in any figure below): 5, " \
           "mean return -5.00" in text
    assert "policy restart at env step 2000: its counters went back from 2000 to 1500 env steps (resumed" in text
    assert "policy restart at env step 2550: its counters went back from 2000 to 0 env steps (a fresh agent)" in text
    assert "| warmup | 2550 - 3050 |" in text
    record = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert (record["act_only_episodes"], record["restarts"], record["steps"]) == (5, 3, 3050)
    assert png.read_bytes().startswith(PNG_MAGIC)


def test_a_fault_before_any_episode_has_no_baseline(tmp_path: Path) -> None:
    records = [("/fault_events", 999.0, _fault("actuator_damage", 999.0))]
    # cflownets pretrain episodes: G's data, not counted in env steps, left out of the curve.
    records += [("/learning/episode", 990.0 + i, json.dumps({"episode": 0, "env_steps": 0, "return": -40.0,
                                                             "phase": "pretrain"})) for i in range(5)]
    records += [("/learning/episode", 1000.0 + i, _episode(i, -20.0, "dual")) for i in range(1, 31)]
    run = read_bag(write_bag(tmp_path / "bag", StoragePlugin.MCAP, records))
    assert (len(run.episodes), run.pretrain_episodes) == (30, 5)
    (fault,) = summarize(run, reference_levels={}).faults
    assert (fault.env_steps, fault.pre_mean, fault.steps_to_recover, fault.post_count) == (0, None, None, 30)
    assert "n/a (no reference level)" in markdown(run, summarize(run, reference_levels={}), "x.png")
    # Recovery under a fault needs no episode before it: only the fault's fresh-learner level.
    (fault,) = summarize(run, reference_levels={"actuator_damage": -25.0}).faults
    assert (fault.pre_mean, fault.threshold, fault.steps_to_recover) == (None, pytest.approx(-27.5), 500)  # -25 - 0.1 x 25


class LockstepRun:
    """Records as the policy node and the fault injector publish them in a lockstep run: each episode is 50
    control steps of 0.02 s of sim time (1 s), then a reset (0.02 s); the sim clock stands still while the
    policy trains at the end of an episode, and the episode's record is stamped (wall time) after training."""

    def __init__(self, wall_start: float = 5000.0) -> None:
        self.records: list[tuple[str, float, str]] = []
        self.wall, self.sim_time = wall_start, 0.0

    def episode(self, env_steps: int, ret: float, phase: str = "dual", training_s: float = 0.4) -> None:
        self.sim_time += 50 * 0.02
        self.wall += 1.0 + training_s  # the episode's steps, then its end-of-episode training
        # The policy's sim time: its last state's stamp (ns) * 1e-9, as online.py computes it.
        record = EpisodeRecord(episode=env_steps // 50, env_steps=env_steps, episode_return=ret, phase=phase,
                               losses={"flow_loss": 1.0}, buffer_size=env_steps, sim_time=self.stamp_ns() * 1e-9,
                               wall_time=self.wall)
        self.records.append(("/learning/episode", self.wall, record.to_json()))
        self.sim_time += 0.02  # the reset before the next episode

    def stamp_ns(self) -> int:
        return round(self.sim_time * 1e9)

    def clock_time(self) -> float:
        """The fault injector's sim time: /clock's sec + nanosec * 1e-9 (not always the float above)."""
        return self.stamp_ns() // 1_000_000_000 + self.stamp_ns() % 1_000_000_000 * 1e-9

    def switch(self, fault: str, sim_time: float, wall_time: float) -> None:
        record = FaultEventRecord(fault=fault, settings={}, sim_time=sim_time, sim_step=round(sim_time / 0.02),
                                  wall_time=wall_time)
        self.records.append(("/fault_events", wall_time, record.to_json()))

    def restart_sim(self) -> None:
        """A sim process that comes back starts its clock at 0."""
        self.sim_time = 0.0


def test_a_switch_during_end_of_episode_training_is_placed_after_that_episode(tmp_path: Path) -> None:
    """The issue's case: `ros2 param set /fault_injector fault actuator_damage` lands while the policy trains
    after episode 59 (env step 2950): applied at that episode's last sim time, published before the
    episode's record. By wall time it went before episode 59 (fault step 2900); by sim time it is after."""
    run = LockstepRun()
    run.switch("none", 0.0, run.wall)
    for i in range(1, 101):
        run.episode(50 * i, -10.0 if i <= 59 else -30.0, "warmup" if i <= 20 else "dual")
        if i == 59:
            run.sim_time -= 0.02  # the clock stands at the episode's last state during training
            _, wall, _ = run.records[-1]
            run.switch("actuator_damage", run.clock_time(), wall - 0.2)  # before the record's stamp
            run.sim_time += 0.02
    bag = write_bag(tmp_path / "bag", StoragePlugin.MCAP, run.records)
    # By wall time the switch would precede episode 59's record (the old placement):
    (switch,) = [json.loads(text) for topic, _, text in run.records if topic == "/fault_events"][1:]
    episode_59 = next(json.loads(t) for topic, _, t in run.records if topic == "/learning/episode"
                      and json.loads(t)["env_steps"] == 2950)
    assert switch["wall_time"] < episode_59["wall_time"]
    # One sim instant, two floats (60.16 and 60.160000000000004): they must compare as one.
    assert switch["sim_time"] == pytest.approx(episode_59["sim_time"]) and switch["sim_time"] < episode_59["sim_time"]

    png, report, summary = cli.analyze(bag, tmp_path / "report", window=10, reference_levels=LEVELS)
    (damage,) = summary.faults
    assert damage.env_steps == 2950
    assert damage.pre_mean == pytest.approx(-10.0)  # episode 59 ran on the intact arm: it is before the switch
    assert damage.post_first_mean == pytest.approx(-30.0)
    assert json.loads((tmp_path / "report" / cli.SUMMARY_JSON).read_text())["fault_step"] == 2950
    assert "| 1 | actuator_damage | 2950 |" in report.read_text()
    assert read_bag(bag).timeline == "sim time"


def test_a_restarted_sim_keeps_one_timeline(tmp_path: Path) -> None:
    """The sim and the policy restart (the policy resumes from its checkpoint at 1500): the sim clock starts at
    0 again. A switch at sim time 5.1 of the new sim belongs after its 5th episode, not back in the first run."""
    run = LockstepRun()
    run.switch("none", 0.0, run.wall)
    for i in range(1, 41):
        run.episode(50 * i, -10.0)
    run.restart_sim()
    run.wall += 30.0
    for k, i in enumerate(range(31, 61), 1):
        run.episode(50 * i, -10.0 if k <= 5 else -30.0)
        if k == 5:
            run.switch("actuator_damage", round(run.sim_time, 6), run.wall + 0.05)
    bag = write_bag(tmp_path / "bag", StoragePlugin.SQLITE3, run.records)
    log = read_bag(bag)
    assert [(r.env_steps, r.from_agent_steps, r.to_agent_steps) for r in log.restarts] == [(2000, 2000, 1500)]
    positions = [e.position for e in log.episodes]
    assert positions == sorted(positions)
    (damage,) = summarize(log, reference_levels=LEVELS).faults
    assert damage.env_steps == 2000 + 5 * 50  # the bag's env-step axis goes on from 2000 after the restart
    assert damage.pre_mean == pytest.approx(-10.0) and damage.post_first_mean == pytest.approx(-30.0)


def test_a_bag_of_a_resumed_policy_starts_at_its_first_episode(tmp_path: Path) -> None:
    """A new bag of a policy resumed from its checkpoint at 2800 env steps: its first episode ends at 2850. The
    phase table and the shaded plot begin there (they said dual 0 - 3900); a switch before it is at 2800."""
    run = LockstepRun()
    run.sim_time = 120.0
    run.switch("actuator_damage", run.sim_time, run.wall)  # the fault was on when the bag began
    for steps in range(2850, 3901, 50):
        run.episode(steps, -20.0)
    png, report, summary = cli.analyze(write_bag(tmp_path / "bag", StoragePlugin.MCAP, run.records),
                                            tmp_path / "report", reference_levels=LEVELS)
    assert summary.phases == [("dual", 2800, 3900)]
    assert "| dual | 2800 - 3900 |" in report.read_text()
    assert summary.faults[0].env_steps == 2800
    assert json.loads((tmp_path / "report" / cli.SUMMARY_JSON).read_text())["fault_step"] == 2800
    # The shading is drawn from summary.phases: a plot from the old table (0 - 3900) differs.
    log = read_bag(tmp_path / "bag")
    learning_curve.plot(log, dataclasses.replace(summary, phases=[("dual", 0, 3900)]), tmp_path / "old.png")
    assert png.read_bytes() != (tmp_path / "old.png").read_bytes()


def _run_analyze(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "winflow_ros.analysis", *args], env=ros_env(),
                          capture_output=True, text=True, timeout=60)


def _assert_clean_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    assert result.stderr.startswith("analyze: error: ")
    for fragment in fragments:
        assert fragment in result.stderr


def test_unrelated_corrupt_and_missing_bags_are_refused_clearly(tmp_path: Path) -> None:
    unrelated = write_bag(tmp_path / "chatter", StoragePlugin.MCAP, [("/chatter", 1.0, "hello")])
    _assert_clean_error(_run_analyze(str(unrelated)), "no learning/episode topic", "/chatter")

    good = designed_run()
    truncated = write_bag(tmp_path / "truncated", StoragePlugin.MCAP, good)
    (mcap,) = truncated.glob("*.mcap")
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 3])
    _assert_clean_error(_run_analyze(str(truncated)), str(truncated))

    damaged = write_bag(tmp_path / "damaged", StoragePlugin.MCAP, good)  # intact ends, garbage inside
    (mcap,) = damaged.glob("*.mcap")
    data = bytearray(mcap.read_bytes())
    data[len(data) // 3: len(data) // 3 + 400] = b"\xab" * 400
    mcap.write_bytes(bytes(data))
    _assert_clean_error(_run_analyze(str(damaged)), str(damaged))

    garbage = write_bag(tmp_path / "garbage", StoragePlugin.SQLITE3, good)
    (db3,) = garbage.glob("*.db3")
    db3.write_bytes(b"this is not sqlite" * 100)
    _assert_clean_error(_run_analyze(str(garbage)), str(garbage))

    no_metadata = write_bag(tmp_path / "no_metadata", StoragePlugin.MCAP, good)
    (no_metadata / "metadata.yaml").write_text("rosbag2_bagfile_information: [")
    _assert_clean_error(_run_analyze(str(no_metadata)), "not a readable rosbag2 bag")

    _assert_clean_error(_run_analyze(str(tmp_path / "nowhere")), "no such bag")
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("*.md"))


def test_default_topics_match_the_recorder_parameter_file() -> None:
    recorder_yaml = yaml.safe_load((REPO / "config" / "recorder.yaml").read_text())
    assert recorder_yaml["recorder"]["ros__parameters"]["topics"] == DEFAULT_TOPICS


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_recorder_keeps_every_message_of_live_publishers(tmp_path: Path, storage: str) -> None:
    """Publishers appear after the recorder; every message, and the transient-local state, is in the bag."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from std_msgs.msg import Float64, String

    bag = tmp_path / "bag"
    rclpy.init()
    node = rclpy.create_node("recorder_test_publisher")
    try:
        topics = ", ".join([*DEFAULT_TOPICS, "chatter"])  # chatter: not a known topic, found on the graph
        with node_process("winflow_ros.nodes.recorder_node",
                          ["--ros-args", "--params-file", str(REPO / "config" / "recorder.yaml"),
                           "-p", f"output:={bag}", "-p", f"storage:={storage}", "-p", f"topics:=[{topics}]"],
                          log_path=tmp_path / "recorder.log") as recorder:
            spin = lambda: rclpy.spin_once(node, timeout_sec=0.05)  # noqa: E731
            wait_until(lambda: "/learning/episode" in {
                n for n, _ in _subscriptions_of(node, "recorder")}, 30, spin, "the recorder's subscriptions")
            latched = QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            faults = node.create_publisher(String, "fault_events", latched)
            phase = node.create_publisher(String, "learning/phase", latched)
            adaptation = node.create_publisher(String, "learning/adaptation", latched)
            episodes = node.create_publisher(String, "learning/episode", QoSProfile(depth=100))
            returns = node.create_publisher(Float64, "learning/episode_return", QoSProfile(depth=100))
            chatter = node.create_publisher(String, "chatter", QoSProfile(depth=100))
            # Transient local: published before the recorder matched, still recorded.
            faults.publish(String(data=_fault("none", time.time(), sim_time=0.0)))
            phase.publish(String(data="dual"))
            adaptation.publish(String(data=_detection(1000, time.time())))
            wait_until(lambda: all(p.get_subscription_count() >= 1
                                   for p in (faults, phase, adaptation, episodes, returns, chatter)),
                       30, spin, "the recorder to match the publishers")
            sent = [(i, -50.0 + i) for i in range(1, 41)]
            for i, ret in sent:  # back to back, no sleeps
                episodes.publish(String(data=_episode(i, ret, "dual", time.time())))
                returns.publish(Float64(data=ret))
                chatter.publish(String(data=f"chat {i}"))
            faults.publish(String(data=_fault("actuator_damage", time.time(), sim_time=1.02 * 41)))
            for _ in range(10):
                spin()
            assert stop_process(recorder) == 0
    finally:
        node.destroy_node()
        rclpy.shutdown()

    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["storage_identifier"] == storage
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in metadata["topics_with_message_count"]}
    assert set(counts) == {"/" + t.lstrip("/") for t in DEFAULT_TOPICS} | {"/chatter"}
    assert counts["/learning/episode"] == counts["/learning/episode_return"] == counts["/chatter"] == 40
    assert counts["/fault_events"] == 2 and counts["/learning/phase"] == 1 and counts["/learning/adaptation"] == 1
    with AnyReader([bag]) as reader:
        connection = next(c for c in reader.connections if c.topic == "/learning/episode_return")
        recorded = [reader.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages([connection])]
    assert recorded == [ret for _, ret in sent]

    out = tmp_path / "report"
    assert cli.main([str(bag), "--out", str(out)]) == 0
    report = (out / cli.REPORT_MD).read_text()
    assert "- episodes: 40, env steps: 2000" in report
    assert "| 1 | actuator_damage | 2000 | not detected |" in report  # the switch came after the last episode
    assert "all detections: change at 1000." in report  # the latched record published before the recorder matched
    assert (out / cli.CURVE_PNG).read_bytes().startswith(PNG_MAGIC)


def test_recorder_stops_soon_while_publishers_go_on(tmp_path: Path) -> None:
    """Stopped while a publisher keeps sending (as in `ros2 launch`, where every node gets the signal): it
    writes what was published before the stop, drops what comes after it, and does not wait for quiet."""
    import os
    import signal

    import rclpy
    from rclpy.qos import QoSProfile
    from std_msgs.msg import String

    bag = tmp_path / "bag"
    rclpy.init()
    node = rclpy.create_node("recorder_stop_publisher")
    sent: list[tuple[int, float]] = []  # (index, wall time when published)
    try:
        with node_process("winflow_ros.nodes.recorder_node", ["--ros-args", "-p", f"output:={bag}"],
                          log_path=tmp_path / "recorder.log") as recorder:
            chatter = node.create_publisher(String, "learning/episode", QoSProfile(depth=1000))
            wait_until(lambda: chatter.get_subscription_count() >= 1, 30,
                       lambda: rclpy.spin_once(node, timeout_sec=0.05), "the recorder to subscribe")
            signalled_at = exited_at = None
            while exited_at is None and len(sent) < 20_000:
                sent.append((len(sent), time.time()))
                chatter.publish(String(data=str(sent[-1][0])))
                time.sleep(0.002)
                if signalled_at is None and len(sent) == 300:
                    os.killpg(recorder.pid, signal.SIGINT)
                    signalled_at = time.time()
                if signalled_at is not None and recorder.poll() is not None:
                    exited_at = time.time()
            assert exited_at is not None and recorder.returncode == 0
    finally:
        node.destroy_node()
        rclpy.shutdown()
    # The old drain waited for 0.3 s without any message, i.e. its 10 s limit under a publisher that goes on.
    assert exited_at - signalled_at < 5.0
    with AnyReader([bag]) as reader:
        recorded = {int(reader.deserialize(raw, c.msgtype).data) for c, _, raw in reader.messages()}
    assert {i for i, t in sent if t < signalled_at} <= recorded  # nothing published before the stop is lost
    assert not recorded & {i for i, t in sent if t > signalled_at + 1.0}  # the recording ends at the stop


def _subscriptions_of(node, name: str) -> list[tuple[str, list[str]]]:
    from rclpy.node import NodeNameNonExistentError

    try:
        return node.get_subscriber_names_and_types_by_node(name, "/")
    except NodeNameNonExistentError:
        return []


def test_recorder_refuses_an_existing_bag_and_a_bad_storage(tmp_path: Path) -> None:
    existing = tmp_path / "existing"
    existing.mkdir()
    cases = [([f"output:={existing}"], "exists already"),
             ([f"output:={tmp_path / 'new'}", "storage:=zip"], "storage must be one of")]
    for parameters, reason in cases:
        args = [item for p in parameters for item in ("-p", p)]
        result = subprocess.run([sys.executable, "-m", "winflow_ros.nodes.recorder_node", "--ros-args", *args],
                                env=ros_env(), capture_output=True, text=True, timeout=60)
        assert result.returncode == 2, result.stdout + result.stderr
        assert reason in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "new").exists() and not any(existing.iterdir())
