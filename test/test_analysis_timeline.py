"""The bag analysis' pure parts on hand-made records, no bag and no ROS: the time line, the env-step axis,
phases, evaluation rounds, the per-switch summary and what the clip and the report take from it."""
from pathlib import Path

import pytest

from winflow_ros.analysis.bag_reader import matches_topic
from winflow_ros.analysis.clip import clip_switches, report_lines
from winflow_ros.analysis.clip_render import ClipResult
from winflow_ros.analysis.records import Detection, Episode, FaultEvent, RunLog
from winflow_ros.analysis.summary import fault_label, summarize, summary_record
from winflow_ros.analysis.timeline import (
    bag_steps,
    env_steps_at,
    evaluation_rounds,
    fault_switches,
    first_step,
    monotone_steps,
    phase_spans,
    place_on_timeline,
)


def episode(steps: int, ret: float = -10.0, phase: str = "dual", time: float = 0.0, sim_time: float | None = None,
            position: float | None = None, **fields) -> Episode:
    return Episode(index=steps // 50, env_steps=steps, ret=ret, phase=phase, time=time, sim_time=sim_time,
                   position=float(steps) if position is None else position, **fields)


def fault(name: str, position: float, time: float = 0.0, sim_time: float | None = None, **settings) -> FaultEvent:
    return FaultEvent(fault=name, settings=settings, time=time, sim_time=sim_time, position=position)


def test_a_topic_matches_under_any_namespace_and_only_whole():
    assert matches_topic("/learning/episode", "learning/episode")
    assert matches_topic("/robot1/learning/episode", "learning/episode")
    assert not matches_topic("/learning/episode_return", "learning/episode")
    assert not matches_topic("/other_learning/episode", "learning/episode")


def test_sim_runs_are_chained_and_a_fault_goes_with_the_run_it_was_applied_in():
    records = [episode(50, time=10.0, sim_time=1.0), episode(100, time=11.0, sim_time=2.0),
               fault("actuator_damage", 0.0, time=11.5, sim_time=2.5),
               # the sim restarted; the fault applied again before the new run's first episode ended
               fault("actuator_damage", 0.0, time=15.0, sim_time=0.3),
               episode(150, time=20.0, sim_time=1.0), episode(200, time=21.0, sim_time=2.0)]
    positions, timeline = place_on_timeline(records)
    # Run 0 ends at sim time 2.5 (its fault event), so run 1 starts 1 s later, at 3.5.
    assert (positions, timeline) == ([1.0, 2.0, 2.5, 3.8, 4.5, 5.5], "sim time")


def test_records_without_sim_times_fall_back_to_wall_time():
    records = [episode(50, time=10.0, sim_time=1.0), episode(100, time=11.0), fault("none", 0.0, time=10.5)]
    assert place_on_timeline(records) == ([10.0, 11.0, 10.5], "wall time")


def test_a_restarted_policy_continues_the_env_step_axis_and_detections_follow_it():
    episodes = [episode(50, position=1.0), episode(100, position=2.0), episode(50, position=3.0),
                episode(100, position=4.0)]
    placed, (restart,) = monotone_steps(episodes)
    assert [e.env_steps for e in placed] == [50, 100, 150, 200]
    assert [e.agent_env_steps for e in placed] == [50, 100, 50, 100]
    assert (restart.env_steps, restart.from_agent_steps, restart.to_agent_steps) == (100, 100, 0)
    assert bag_steps(50, 1.5, placed) == 50  # the first agent's step 50
    assert bag_steps(50, 3.5, placed) == 150  # the restarted agent's step 50
    assert bag_steps(75, 3.5, placed) == 75  # no episode with that count: the count itself


def test_switches_phases_and_the_env_step_of_a_place():
    events = [fault("none", 0.5), fault("actuator_damage", 1.5, scale=0.25),
              fault("actuator_damage", 2.5, scale=0.25), fault("actuator_damage", 3.5, scale=0.5), fault("none", 4.5)]
    assert [e.position for e in fault_switches(events)] == [1.5, 3.5, 4.5]
    resumed = [episode(1050, phase="warmup", position=1.0), episode(1100, phase="warmup", position=2.0),
               episode(1150, position=3.0), episode(1200, position=4.0)]
    assert first_step(resumed) == 1000 and first_step([]) == 0
    assert phase_spans(resumed) == [("warmup", 1000, 1100), ("dual", 1100, 1200)]
    assert [env_steps_at(place, resumed) for place in (0.5, 2.0, 2.5, 9.0)] == [1000, 1100, 1100, 1200]


def test_an_evaluation_round_is_one_point_with_its_spread():
    evaluation = [episode(100, ret=-4.0, evaluation=True, evaluation_round=0, position=1.0),
                  episode(100, ret=-6.0, evaluation=True, evaluation_round=0, position=1.1),
                  episode(200, ret=-3.0, evaluation=True, evaluation_round=1, position=2.0)]
    first, second = evaluation_rounds(evaluation)
    assert (first.env_steps, first.ret, first.spread) == (100, -5.0, 1.0)
    assert (second.ret, second.spread) == (-3.0, 0.0)
    assert evaluation_rounds([episode(100, evaluation=True)]) == []  # older bags: no rounds


def test_the_summary_of_a_switch_its_recovery_detection_and_what_the_clip_and_json_take():
    # 10 training episodes at -5, a damage switch after step 500, then 10 at -12 and 10 at -9.
    returns = [-5.0] * 10 + [-12.0] * 10 + [-9.0] * 10
    episodes = [episode(50 * (k + 1), ret=r, position=float(k + 1)) for k, r in enumerate(returns)]
    switch = fault("actuator_damage", 10.5, time=1010.5, scale=0.25)
    run = RunLog(bag=Path("bag"), episodes=episodes, fault_events=[switch], skipped_records=0,
                 detections=[Detection("change", 200, 150, 0.0), Detection("change", 700, 650, 0.0)])
    summary = summarize(run, window=5, reference_levels={"actuator_damage": -9.5}, final_episodes=5)
    (report,) = summary.faults
    assert (report.env_steps, report.pre_mean, report.post_first_mean) == (500, -5.0, -12.0)
    assert (report.reference, report.reference_kind) == (-9.5, "fresh learner")
    assert report.threshold == pytest.approx(-9.5 - 0.1 * (-9.5 + 11.8))
    # Threshold -9.73: the window of one -12 and four -9 (mean -9.6) is the first that stays above it; it ends
    # at episode 24 (step 1200), 700 steps after the switch.
    assert report.steps_to_recover == 700
    assert (report.detection_step, report.detection_delay, summary.false_alarms) == (700, 200, 1)
    assert (summary.final_mean, summary.final_std, summary.final_count) == (-9.0, 0.0, 5)
    record = summary_record(run, summary)
    assert (record["fault"], record["fault_step"], record["steps_to_recover"], record["detection_delay"]) == (
        "actuator_damage", 500, 700, 200)
    assert record["pre_fault_sampled_return"] == -5.0 and record["final_sampled_return"] == pytest.approx(-10.5)
    assert fault_label(switch) == "actuator_damage (scale=0.25)" and fault_label(fault("none", 0.0)) == "none"
    (clip_switch,) = clip_switches(summary)
    assert (clip_switch.label, clip_switch.env_steps, clip_switch.time) == ("actuator_damage (scale=0.25)", 500, 1010.5)


def test_the_report_embeds_the_clip_or_says_why_there_is_none(tmp_path):
    assert report_lines(None, "no OpenGL") == ["No clip of the arm: no OpenGL."]
    result = ClipResult(mp4=tmp_path / "arm_clip.mp4", strip=tmp_path / "arm_clip.png", frames=50, clip_seconds=2.0,
                        render_seconds=1.0, backend="egl")
    lines = report_lines(result)
    assert lines[0] == "![the arm before and after each fault switch](arm_clip.png)"
    assert "[arm_clip.mp4](arm_clip.mp4), 2 s" in lines[2]
