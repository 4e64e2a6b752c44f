"""The fault detector: CUSUM tests on recorded G-error series and on synthetic ones, and the FaultMonitor."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from winflow_ros.flownets.adaptation import FaultMonitor
from winflow_ros.flownets.neighbours import (
    CHANGED_RATIO, FAMILIAR_RATIO, NEIGHBOURS, Neighbourhood, changed_ratios, changed_share, nearest,
)
from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.detector import ChangeDetector, DetectorSettings, replay_changes
from winflow_ros.flownets.networks import RetrievalNetwork

SERIES = json.loads((Path(__file__).parent / "data" / "g_error_series.json").read_text())["series"]


def _run(detector: ChangeDetector, rows: list) -> list:
    found = []
    for env_step, fault, error in rows:
        detection = detector.update(error, env_step)
        if detection is not None:
            found.append((detection, fault))
    return found


@pytest.mark.parametrize("seed", sorted(SERIES))
def test_recorded_series_quiet_while_learning_and_detects_the_first_fault_within_1000_steps(seed):
    rows = SERIES[seed]["rows"]
    switch = next(step for step, fault, _ in rows if fault != "none") - 50  # the episode before the first faulty one
    found = _run(ChangeDetector(DetectorSettings(), "up"), rows)
    assert [d for d, _ in found if d.env_step <= switch] == []  # 13k steps of normal learning, no alarm
    first = next(d for d, _ in found if d.env_step > switch)
    assert first.direction == "up" and first.env_step - switch <= 1000
    assert first.change_step >= switch - 500  # Page's change point lies near the switch, not in the far past


def test_recorded_actuator_damage_is_detected_within_250_steps():
    rows = SERIES["seed0"]["rows"]
    found = _run(ChangeDetector(DetectorSettings(), "up"), rows)
    damage = [d for d, fault in found if fault == "actuator_damage"]
    assert damage and damage[0].env_step - 15_000 <= 250


@pytest.mark.parametrize("direction", ["up", "down"])  # the monitor's change test and its revert test
def test_stationary_heavy_tailed_signal_gives_no_alarm_in_5_times_100k_steps(direction):
    for seed in range(5):
        rng = np.random.default_rng(seed)
        detector = ChangeDetector(DetectorSettings(), direction)
        values = np.exp(rng.standard_t(df=5, size=2_000) * 0.7 - 5.0)  # 2000 episodes = 100k env steps
        assert [detector.update(float(value), 50 * (index + 1)) for index, value in enumerate(values)] == [None] * 2_000


def test_a_step_is_detected_once_then_the_detector_rearms_and_finds_the_way_back():
    rng = np.random.default_rng(0)
    detector = ChangeDetector(DetectorSettings(), "both")
    levels = [-5.0] * 100 + [-3.0] * 100 + [-5.0] * 100
    found = [detector.update(math.exp(level + 0.5 * rng.standard_normal()), 50 * (i + 1)) for i, level in enumerate(levels)]
    detections = [d for d in found if d is not None]
    assert [d.direction for d in detections] == ["up", "down"]
    assert 100 * 50 < detections[0].env_step <= 110 * 50 and 200 * 50 < detections[1].env_step <= 210 * 50
    assert detections[0].baseline == pytest.approx(math.exp(-5.0), rel=0.3)


def test_one_sided_detectors_ignore_the_other_direction():
    rng = np.random.default_rng(1)
    falling = [math.exp((-3.0 if i < 60 else -6.0) + 0.3 * rng.standard_normal()) for i in range(200)]
    assert [ChangeDetector(DetectorSettings(), "up").update(v, 50 * (i + 1)) for i, v in enumerate(falling)] == [None] * 200
    down = ChangeDetector(DetectorSettings(), "down")
    assert [d.direction for i, v in enumerate(falling) if (d := down.update(v, 50 * (i + 1)))] == ["down"]


def test_bad_input_is_refused_and_changes_nothing():
    detector = ChangeDetector()
    detector.update(0.01, 50)
    before = detector.state_dict()
    for bad in (float("nan"), -1.0, float("inf"), "0.1", True):
        with pytest.raises(ValueError):
            detector.update(bad, 100)
    with pytest.raises(ValueError, match="went back"):
        detector.update(0.01, 10)
    assert detector.state_dict() == before
    with pytest.raises(ValueError):
        ChangeDetector(DetectorSettings(), "sideways")
    for bad_settings in ({"threshold": 0}, {"drift": 3.5}, {"window": 2}, {"gap": -1}):
        with pytest.raises(ValueError):
            DetectorSettings(**bad_settings)


def test_state_dict_round_trip_continues_identically():
    rows = SERIES["seed1"]["rows"]
    straight = ChangeDetector(DetectorSettings(), "up")
    first = _run(straight, rows[:150])
    resumed = ChangeDetector(DetectorSettings(), "up")
    resumed.load_state_dict(json.loads(json.dumps(straight.state_dict())))
    assert [d for d, _ in _run(straight, rows[150:])] == [d for d, _ in _run(resumed, rows[150:])]
    assert first == [] or all(d.env_step <= rows[149][0] for d, _ in first)


def _transitions(retrieval: RetrievalNetwork, rng: np.random.Generator, noise: float) -> tuple[torch.Tensor, ...]:
    """50 transitions whose parent is G's own prediction plus noise: G's error is about noise**2."""
    next_obs = torch.from_numpy(rng.standard_normal((50, 10)).astype(np.float32))
    action = torch.from_numpy(rng.uniform(-1, 1, (50, 2)).astype(np.float32))
    with torch.no_grad():
        parent = retrieval(next_obs, action) + noise * torch.from_numpy(rng.standard_normal((50, 10)).astype(np.float32))
    return parent, action, next_obs


class ReactConfig:
    reaction, adapt_steps, adapt_react_min_change, adapt_reset_min_change, adapt_flow_reset = True, 2_000, 0.1, 0.1, "none"


def test_monitor_detects_a_change_then_its_revert_and_plans_the_reaction():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    retrieval = RetrievalNetwork(10, 2, 16, 2)
    monitor = FaultMonitor(DetectorSettings())
    records, step = [], 0
    for noise, episodes in ((0.05, 60), (0.3, 60), (0.05, 60)):  # intact, broken, repaired
        for _ in range(episodes):
            step += 50
            record = monitor.observe_episode(retrieval, *_transitions(retrieval, rng, noise), step)
            if record is not None:
                monitor.react(record, ReactConfig)
                records.append(record)
    assert [record["kind"] for record in records] == ["change", "revert"]
    assert 3_000 < records[0]["env_step"] <= 3_500 and 6_000 < records[1]["env_step"] <= 6_500
    assert monitor.detections == records and monitor.reference is None

    class Config:
        reaction, target_update_rate, retrieval_updates_per_episode = True, 0.005, 10
        adapt_recent_fraction, adapt_target_rate, adapt_retrieval_updates = 0.5, 0.02, 40
        adapt_recent_fraction_after, adapt_share_follows_change = 0.25, False
        adapt_retrieval_recent_fraction, adapt_stale_inflow = 1.0, "observed"
        flow_updates_per_episode, adapt_flow_updates_per_episode = 50, 100

    during = monitor.plan(Config, records[1]["env_step"] + 100, buffer_size=10_000)
    assert during.recent_window == records[1]["env_step"] + 100 - records[1]["change_step"]
    assert (during.recent_fraction, during.target_update_rate, during.retrieval_updates) == (0.5, 0.02, 40)
    assert (during.retrieval_recent_fraction, during.stale_inflow, during.flow_updates) == (1.0, "observed", 100)
    after = monitor.plan(Config, records[1]["env_step"] + 2_000, buffer_size=10_000)
    # After the reaction G keeps its share of transitions since the change, at the usual update count, F its
    # lasting share, and F's older steps their inflow.
    assert (after.recent_window, after.recent_fraction, after.retrieval_recent_fraction) == (
        records[1]["env_step"] + 2_000 - records[1]["change_step"], 0.25, 1.0)
    assert (after.target_update_rate, after.retrieval_updates, after.stale_inflow, after.flow_updates) == (
        0.005, 10, "observed", 50)
    # With adapt_share_follows_change the lasting share is scaled by how much of the arm the change altered.
    monitor.detections[-1]["changed_share"], Config.adapt_share_follows_change = 0.4, True
    assert monitor.plan(Config, records[1]["env_step"] + 2_000, buffer_size=10_000).recent_fraction == 0.25 * 0.4
    assert monitor.plan(Config, records[1]["env_step"] + 100, buffer_size=10_000).recent_fraction == 0.5
    # A later detection that started no reaction leaves the lasting share to the one that did.
    monitor.detections.append({**records[1], "changed_share": 0.02, "reacted": False})
    assert monitor.plan(Config, records[1]["env_step"] + 2_000, buffer_size=10_000).recent_fraction == 0.25 * 0.4
    Config.reaction = False
    assert monitor.plan(Config, records[1]["env_step"] + 100, buffer_size=10_000).recent_window == 0



def test_the_discount_follows_the_authority_a_reacting_change_measured_until_a_reacting_revert():
    monitor = FaultMonitor(DetectorSettings())

    class Config:
        reaction, discount, adapt_horizon_power = True, 0.95, 0.5

    assert monitor.discount(Config) == 0.95  # no detection yet
    monitor.detections.append({"kind": "change", "reacted": True, "authority": 0.25})
    assert monitor.discount(Config) == pytest.approx(0.975)  # a quarter of the torque: twice the horizon
    monitor.detections.append({"kind": "change", "reacted": False, "authority": 1.0})  # no reaction: as at the last
    assert monitor.discount(Config) == pytest.approx(0.975)
    monitor.detections.append({"kind": "revert", "reacted": False})
    assert monitor.discount(Config) == pytest.approx(0.975)
    monitor.detections.append({"kind": "revert", "reacted": True})  # the arm is back as G knew it
    assert monitor.discount(Config) == 0.95
    monitor.detections.append({"kind": "change", "authority": 0.64})  # records from before `reacted` all reacted
    assert monitor.discount(Config) == pytest.approx(0.96)
    Config.adapt_horizon_power = 1.0
    assert monitor.discount(Config) == pytest.approx(0.968)
    monitor.detections.append({"kind": "change", "reacted": True})  # records from before the authority: unmeasured
    assert monitor.discount(Config) == 0.95
    monitor.detections[-1]["authority"] = 0.25
    Config.reaction = False
    assert monitor.discount(Config) == 0.95
    Config.reaction, Config.adapt_horizon_power = True, 0.0
    assert monitor.discount(Config) == 0.95


def test_a_replay_finds_what_the_live_detector_found_and_min_level_drops_rises_of_tiny_errors():
    rows = SERIES["seed0"]["rows"]
    series = [(env_step, error) for env_step, _, error in rows]
    live, detector = [], ChangeDetector(DetectorSettings(), "up")
    for env_step, error in series:  # the monitor's change test: re-armed after each detection
        if (detection := detector.update(error, env_step)) is not None:
            live.append(detection)
            detector = ChangeDetector(DetectorSettings(), "up")
    assert replay_changes(series, DetectorSettings()) == live and live
    # A ten-fold rise from 1e-4 is a change in log space, and still an error far below 0.01.
    rng = np.random.default_rng(0)
    tiny = [(50 * (i + 1), float(np.exp(rng.normal(-9.2 if i < 100 else -6.9, 0.3)))) for i in range(200)]
    assert len(replay_changes(tiny, DetectorSettings())) == 1
    assert replay_changes(tiny, DetectorSettings(), min_level=0.01) == []
    with pytest.raises(ValueError, match="min_level"):
        replay_changes(tiny, DetectorSettings(), min_level=-1.0)


def test_nearest_is_about_one_spacing_inside_the_data_large_outside_it_and_finds_the_neighbours():
    rng = np.random.default_rng(0)
    scale = np.array([1.0] * 6 + [10.0] * 6)  # velocities ten times wider than angles: standardised away
    reference = rng.standard_normal((8192, 12)) * scale
    inside, _ = nearest(reference, rng.standard_normal((200, 12)) * scale)
    assert 0.8 < float(np.median(inside)) < 1.25 and float(np.mean(inside <= FAMILIAR_RATIO)) > 0.95
    outside = rng.standard_normal((50, 12)) * scale
    outside[:, 0] += 8.0  # one angle far outside what the data covers
    assert float(nearest(reference, outside)[0].min()) > FAMILIAR_RATIO
    copies, index = nearest(reference, reference[[5, 700]], count=NEIGHBOURS)
    assert index.shape == (2, NEIGHBOURS) and list(index[:, 0]) == [5, 700] and float(copies.max()) < 1e-6


def _episode_with_neighbours(retrieval: RetrievalNetwork, rng: np.random.Generator, fresh_noise: float,
                             stored_noise: float, novel: int) -> tuple[tuple[torch.Tensor, ...], Neighbourhood]:
    """50 fresh transitions with G's error about fresh_noise**2, each with NEIGHBOURS stored ones close to it in
    G's input whose error is about stored_noise**2; the first `novel` fresh ones lie outside G's data."""
    parent, action, next_obs = _transitions(retrieval, rng, fresh_noise)
    near_next = next_obs[:, None, :] + 0.01 * torch.from_numpy(rng.standard_normal((50, NEIGHBOURS, 10)).astype(np.float32))
    near_action = action[:, None, :].expand(50, NEIGHBOURS, 2).clone()
    with torch.no_grad():
        near_parent = retrieval(near_next, near_action) + stored_noise * torch.from_numpy(
            rng.standard_normal((50, NEIGHBOURS, 10)).astype(np.float32))
    novelty = np.where(np.arange(50) < novel, 5.0, 0.5)
    return (parent, action, next_obs), Neighbourhood(novelty, near_parent, near_action, near_next)


def test_the_local_signal_ignores_new_states_and_faster_motion_and_finds_a_changed_arm():
    torch.manual_seed(0)
    retrieval = RetrievalNetwork(10, 2, 16, 2)
    found = {}
    # (fresh noise, stored neighbours' noise, novel transitions of 50, episodes): intact; the policy reaching
    # states G has not seen (15 of 50, error 100-fold there); faster motion, where G's error is higher on the
    # fresh transitions and on the stored ones beside them alike; then the arm changes (fresh error only).
    phases = ((0.05, 0.05, 0, 60), (0.05, 0.05, 15, 60), (0.15, 0.15, 0, 60), (0.5, 0.15, 0, 40))
    for signal in ("episode", "familiar", "local"):
        rng = np.random.default_rng(1)
        monitor, step, found[signal] = FaultMonitor(DetectorSettings()), 0, []
        for fresh_noise, stored_noise, novel, episodes in phases:
            for _ in range(episodes):
                step += 50
                transitions, hood = _episode_with_neighbours(retrieval, rng, fresh_noise, stored_noise, novel)
                if novel:  # far from G's data its error is larger
                    transitions[0][:novel] += 0.5 * torch.randn(novel, 10)
                record = monitor.observe_episode(retrieval, *transitions, step, hood, signal=signal, min_share=0.2)
                if record is not None:
                    found[signal].append(record["env_step"])
        step_, error, familiar_error, share, local_ratio, local_all_ratio, *_ = monitor.signals[70]  # novel states
        assert share == pytest.approx(0.7) and familiar_error < error and 0.7 < local_ratio < 1.4
        assert local_all_ratio > 4.0  # over every transition the new states count: it cannot tell them apart
        assert 0.7 < monitor.signals[150][4] < 1.4 and monitor.signals[-1][4] > 4.0 and monitor.signals[-1][5] > 4.0
    assert any(3_000 < at <= 6_000 for at in found["episode"])  # the new states raise the episode's error
    assert [at for at in found["familiar"] if at <= 6_000] == []  # not the familiar transitions'
    assert any(6_000 < at <= 9_000 for at in found["familiar"])  # faster motion does
    assert [at for at in found["local"] if at <= 9_000] == []  # not against the neighbours' error
    assert any(9_000 < at <= 9_500 for at in found["local"])  # the changed arm does, within 500 steps


def test_local_sa_keeps_the_stopped_joint_that_the_familiar_cut_by_gs_input_drops():
    """A joint stopped at a new limit: the arm starts from a familiar (s, a) and ends in a child state G has not
    seen, so the stopped transitions are novel by G's input (s', a) and familiar by the arm's input (s, a).
    Neighbours by (s, a) keep them and find the change; local (by G's input) leaves them out and does not."""
    torch.manual_seed(0)
    retrieval = RetrievalNetwork(10, 2, 16, 2)
    found, records = {}, {}
    for signal in ("local", "local_sa"):
        rng = np.random.default_rng(3)
        monitor, step, found[signal] = FaultMonitor(DetectorSettings()), 0, []
        for stopped, episodes in ((0, 80), (20, 40)):  # then 20 of 50 transitions at the new limit
            for _ in range(episodes):
                step += 50
                transitions, hood = _episode_with_neighbours(retrieval, rng, 0.05, 0.05, stopped)
                if stopped:
                    transitions[0][:stopped] += 0.5 * torch.randn(stopped, 10)  # not where the intact arm led
                arm_hood = Neighbourhood(np.full(50, 0.5), hood.obs, hood.action, hood.next_obs)
                record = monitor.observe_episode(retrieval, *transitions, step, hood, arm_hood,
                                                 signal=signal, min_share=0.3)
                if record is not None:
                    found[signal].append(record["env_step"])
        records[signal] = monitor.signals
    share_sa, ratio_sa = records["local_sa"][-1][6:]
    assert share_sa == 1.0 and ratio_sa > 4.0 and 0.7 < records["local"][-1][4] < 1.4
    assert 0.7 < records["local_sa"][60][7] < 1.4  # intact: about 1, as the ratio by G's input
    assert found["local"] == []
    assert len(found["local_sa"]) == 1 and 4_000 < found["local_sa"][0] <= 4_500


def test_a_rise_below_min_level_rearms_the_change_test_without_a_detection():
    torch.manual_seed(0)
    rng = np.random.default_rng(2)
    retrieval = RetrievalNetwork(10, 2, 16, 2)
    found = {}
    for min_level in (0.0, 0.05):
        monitor, step = FaultMonitor(DetectorSettings()), 0
        for noise, episodes in ((0.01, 60), (0.05, 60)):  # error 1e-4, then 25-fold: still 0.0025
            for _ in range(episodes):
                step += 50
                monitor.observe_episode(retrieval, *_transitions(retrieval, rng, noise), step, min_level=min_level)
        found[min_level] = monitor.detections
    assert len(found[0.0]) == 1 and found[0.0][0]["level"] < 0.05
    assert found[0.05] == [] and monitor.reference is None


LOCAL25K = Path(__file__).resolve().parents[1] / "docs" / "results" / "local25k"


def test_replaying_a_committed_run_gives_the_live_monitors_detections():
    """docs/results/local25k ran with the local signal live (share >= 0.3, no ratio floor, spread floor 0.05),
    where every detection was a change: bench_detector's replay of the recorded series must find exactly those."""
    import sys

    sys.path.insert(0, str(LOCAL25K.parents[2] / "bench"))
    from bench_detector import load

    series = load([str(LOCAL25K)])
    settings = DetectorSettings(min_spread=0.05)  # the spread floor when that run was made
    assert len(series) == 6 and len({entry.normal_phase for entry in series}) == 3
    for entry in series:
        run = json.loads((LOCAL25K / "runs" / f"{entry.name}.json").read_text("utf-8"))
        live = [(record["env_step"], record["change_step"]) for record in run["detections"]]
        replayed = replay_changes(entry.points("local", 0.3), settings)
        assert live and [(d.env_step, d.change_step) for d in replayed] == live
        # the floor drops only rises none of whose episodes since the change point reaches a ratio of 4
        floored = [d.env_step for d in replay_changes(entry.points("local", 0.3), settings, min_level=4.0)]
        assert floored == [d.env_step for d in replayed if d.peak_level >= 4.0]


def test_the_monitor_takes_the_ratio_floor_from_the_config_for_the_ratio_signals_only():
    """FaultMonitor.test_episode on a real buffer: G's error jumps 100-fold on fresh episodes (the arm changed,
    the stored data did not); detector_min_ratio above any ratio suppresses the local detection, and does
    not touch the whole-episode signal."""
    from winflow_ros.flownets import WINFlowNetsConfig
    from winflow_ros.flownets.buffer import EpisodeReplayBuffer

    torch.manual_seed(0)
    retrieval = RetrievalNetwork(10, 2, 16, 2)
    found = {}
    for signal, min_ratio in (("local", 0.0), ("local", 1e6), ("episode", 1e6)):
        rng = np.random.default_rng(3)
        config = WINFlowNetsConfig(detector_signal=signal, detector_min_ratio=min_ratio, reaction=False)
        buffer, monitor, step = EpisodeReplayBuffer(20_000, 10, 2), FaultMonitor(DetectorSettings()), 0
        for noise, episodes in ((0.02, 80), (0.2, 30)):
            for _ in range(episodes):
                parent, action, next_obs = _transitions(retrieval, rng, noise)
                for index in range(50):
                    buffer.add(parent[index].numpy(), action[index].numpy(), 0.0, next_obs[index].numpy(), 0.0, index == 49)
                step += 50
                monitor.test_episode(retrieval, buffer, 50, step, config, "ieee")
        found[signal, min_ratio] = [record["env_step"] for record in monitor.detections]
        assert monitor.signals[80][4] > 10.0  # the first changed episode: its error against the stored neighbours'
    assert found["local", 0.0] and 4_000 < found["local", 0.0][0] <= 4_500
    assert found["local", 1e6] == []
    assert found["episode", 1e6] and 4_000 < found["episode", 1e6][0] <= 4_500


def _stored_arm(retrieval: RetrievalNetwork, rng: np.random.Generator, older: int, newest: int,
                changed: int) -> EpisodeReplayBuffer:
    """A buffer of transitions G fits (noise 0.05), whose newest `newest` hold `changed` that lead elsewhere:
    their parent s is drawn as every other parent (the arm's input stays familiar), but from another child."""
    buffer = EpisodeReplayBuffer(older + newest, 10, 2)
    for count, moved in ((older, 0), (newest, changed)):
        next_obs = rng.standard_normal((count, 10)).astype(np.float32)
        action = rng.uniform(-1, 1, (count, 2)).astype(np.float32)
        led_from = next_obs.copy()
        led_from[rng.permutation(count)[:moved]] = rng.standard_normal((moved, 10))
        with torch.no_grad():
            obs = retrieval(torch.from_numpy(led_from), torch.from_numpy(action)).numpy()
        obs += 0.05 * rng.standard_normal(obs.shape).astype(np.float32)
        for index in range(count):
            buffer.add(obs[index], action[index], 0.0, next_obs[index], 0.0, episode_end=False)
            if index % 50 == 49:
                buffer.close_episode()
    return buffer


def test_changed_share_is_the_share_of_newest_transitions_that_no_longer_do_what_the_arm_did():
    torch.manual_seed(0)
    retrieval = RetrievalNetwork(10, 2, 16, 2)
    shares = {}
    for changed in (0, 150, 500):
        buffer = _stored_arm(retrieval, np.random.default_rng(changed), 10_000, 500, changed)
        fresh, older = changed_ratios(retrieval, buffer, 500)
        assert len(older) > 900 and 0.5 < np.median(older) < 2.0  # held-out older transitions: about 1
        shares[changed] = changed_share(fresh, older, CHANGED_RATIO)
    assert shares[0] < 0.05 and 0.2 < shares[150] < 0.4 and shares[500] > 0.9
    # Too little older data to compare with: not measured.
    assert changed_ratios(retrieval, _stored_arm(retrieval, np.random.default_rng(1), 1_000, 500, 0), 500) is None
    # Nothing familiar to measure: counted as all changed (the share the config asks for, unscaled).
    assert changed_share(np.array([]), np.ones(10), CHANGED_RATIO) == 1.0
