"""One benchmark run in this process: the fault protocol and resuming from a run's own checkpoint.

Real MuJoCo, real WINFlowNets and SB3 training at tiny budgets.
"""
import pytest

from winflow_ros.benchmark.runs import execute_chain, execute_run
from winflow_ros.benchmark.spec import RunSpec, flownets_spec_config
from winflow_ros.flownets import WINFlowNetsConfig

NORMAL_STEPS, FAULT_STEPS, EVAL_EVERY = 200, 100, 50
TINY_FLOWNETS = WINFlowNetsConfig(warmup_steps=100, candidate_actions=64, flow_actions=8, flow_batch_episodes=2)


def tiny_spec(method: str, condition: str = "actuator_damage", seed: int = 0) -> RunSpec:
    config = flownets_spec_config(TINY_FLOWNETS, method, seed) if method.startswith(("winflownets", "cflownets")) else None
    return RunSpec(
        method=method, condition=condition, seed=seed, normal_steps=NORMAL_STEPS,
        fault_steps=0 if condition == "normal" else FAULT_STEPS, eval_every=EVAL_EVERY, eval_episodes=2,
        flownets_config=config,
    )


def without_wall_time(records):
    return [{key: value for key, value in record.items() if key != "wall_time_s"} for record in records]


class Interrupt(Exception):
    """Stands in for a killed worker: raised from the progress callback after some evaluations."""


def interrupting_progress(after_lines: int, seen: list[str]):
    def progress(line: str) -> None:
        seen.append(line)
        if len(seen) == after_lines:
            raise Interrupt(line)
    return progress


@pytest.mark.parametrize("method", ["winflownets", "sac"])
def test_the_fault_phase_continues_with_the_normal_phase_buffer(method):
    result = execute_run(tiny_spec(method).to_dict(), None, progress=lambda line: None)
    records = result["records"]
    normal = [record for record in records if record["phase"] == "normal"]
    fault = [record for record in records if record["phase"] == "fault"]
    assert [record["phase_step"] for record in normal] == [0, 50, 100, 150, 200]
    assert [record["phase_step"] for record in fault] == [0, 50, 100]
    assert [record["step"] for record in fault] == [200, 250, 300]
    # The buffer is carried over: the fault phase starts with the normal phase's transitions and adds to them.
    assert normal[-1]["buffer_size"] == NORMAL_STEPS
    assert [record["buffer_size"] for record in fault] == [NORMAL_STEPS, NORMAL_STEPS + 50, NORMAL_STEPS + 100]
    # Same policy, weakened arm: the evaluation at the switch already sees the fault.
    assert fault[0]["eval_mean"] != normal[-1]["eval_mean"]
    assert result["env_steps"] == NORMAL_STEPS + FAULT_STEPS
    if method.startswith(("winflownets", "cflownets")):  # the sampled return of the last dual episodes
        counters = result["counters"]
        assert 0 < counters["sampled_episodes"] <= 20 and -200 < counters["sampled_return"] < 0
        assert counters["flow_beta"] == result["method_config"]["flow_beta"]  # not tuned: as configured
        # The flow methods' fault monitor: its detections (none in these few episodes, before its baseline is set).
        assert result["detections"] == []
        # The series the detector saw: G's error on each dual-phase episode, at that episode's env step,
        # on its familiar transitions with their share, the local ratios, the share familiar by the arm's input
        # (s, a) and the local ratio on those (None until the buffer is large enough).
        signal = result["detector_signal"]
        steps = [step for step, *_ in signal]
        assert len(steps) >= 2 and steps[-1] == NORMAL_STEPS + FAULT_STEPS
        assert all(later - earlier == 50 for earlier, later in zip(steps, steps[1:]))  # one per 50-step episode
        assert all(len(entry) == 8 and entry[1] > 0 for entry in signal)
        assert all(share is None or 0 <= share <= 1 for entry in signal for share in (entry[3], entry[6]))
        assert all(ratio is None or ratio > 0 for entry in signal for ratio in (*entry[4:6], entry[7]))
    else:
        assert result["detections"] is None and result["detector_signal"] is None  # no detector


def test_ppo_has_no_replay_buffer_to_carry():
    records = execute_run(tiny_spec("ppo", "reduced_rom").to_dict(), None, progress=lambda line: None)["records"]
    assert {record["buffer_size"] for record in records} == {None}
    assert records[-1]["step"] == NORMAL_STEPS + FAULT_STEPS  # stopped at the budget, not at a 2048-step rollout


def test_a_fault_run_repeats_the_normal_run_in_its_normal_phase():
    normal = execute_run(tiny_spec("winflownets", "normal").to_dict(), None, progress=lambda line: None)
    faulted = execute_run(tiny_spec("winflownets", "reduced_rom").to_dict(), None, progress=lambda line: None)
    assert without_wall_time(normal["records"]) == without_wall_time(
        [record for record in faulted["records"] if record["phase"] == "normal"]
    )


@pytest.mark.parametrize(
    ("method", "interrupt_after", "resumed_from"),
    [
        # WINFlowNets checkpoints at every evaluation here: stopped during the 4th (step 150) -> resumes at 100.
        ("winflownets", 4, 100),
        # SB3 checkpoints at the fault switch: stopped at the fault phase's 2nd evaluation -> resumes at 200.
        ("sac", 7, 200),
    ],
)
def test_a_resumed_run_gives_the_records_of_an_uninterrupted_one(tmp_path, method, interrupt_after, resumed_from):
    spec = tiny_spec(method).to_dict()
    straight = execute_run(spec, None, progress=lambda line: None)
    checkpoint_dir = tmp_path / "checkpoint"
    seen: list[str] = []
    with pytest.raises(Interrupt):
        execute_run(spec, str(checkpoint_dir), checkpoint_interval_s=0.0, progress=interrupting_progress(interrupt_after, seen))
    assert (checkpoint_dir / "state.json").is_file()
    lines: list[str] = []
    resumed = execute_run(spec, str(checkpoint_dir), checkpoint_interval_s=0.0, progress=lines.append)
    assert any(f"resuming from its checkpoint at step {resumed_from}" in line for line in lines)
    assert resumed["timing"]["resumed_from_step"] == resumed_from
    assert resumed["timing"]["sessions"] == 2
    assert without_wall_time(resumed["records"]) == without_wall_time(straight["records"])
    assert resumed["counters"] == straight["counters"]  # the sampled returns are carried in the checkpoint
    assert resumed["detections"] == straight["detections"]
    assert resumed["detector_signal"] == straight["detector_signal"]


@pytest.mark.parametrize("method", ["winflownets", "sac"])
def test_a_chain_trains_the_normal_phase_once_and_gives_the_records_of_separate_runs(tmp_path, method):
    damage, rom = tiny_spec(method, "actuator_damage"), tiny_spec(method, "reduced_rom")
    alone = [execute_run(spec.to_dict(), None, progress=lambda line: None) for spec in (damage, rom)]
    lines: list[str] = []
    folders = [str(tmp_path / "damage"), str(tmp_path / "rom")]
    chained = execute_chain([damage.to_dict(), rom.to_dict()], folders, progress=lines.append)
    for run_alone, run_chained in zip(alone, chained):
        assert without_wall_time(run_chained["records"]) == without_wall_time(run_alone["records"])
        assert run_chained["counters"] == run_alone["counters"]
    # The second run trained only its fault phase: it started at the first run's switch.
    assert any(f"resuming from the normal phase of {damage.run_id} at step {NORMAL_STEPS}" in line for line in lines)
    assert not any(line.startswith(f"[{rom.run_id}] normal") for line in lines)
    assert chained[1]["timing"]["normal_phase_from"] == damage.run_id
    assert chained[0]["timing"]["normal_phase_from"] is None
    # Started again, a chain whose runs have finished returns their results without training.
    lines.clear()
    again = execute_chain([damage.to_dict(), rom.to_dict()], folders, progress=lines.append)
    assert again == chained and lines == []


def test_a_chain_refuses_runs_with_different_normal_phases():
    with pytest.raises(ValueError, match="must share their normal phase"):
        execute_chain([tiny_spec("sac").to_dict(), tiny_spec("sac", seed=1).to_dict()], [None, None])


@pytest.mark.parametrize(
    ("method", "condition", "interrupt_after", "pattern"),
    [("winflownets", "normal", 3, "agent-*.ckpt"), ("sac", "actuator_damage", 7, "model-*.zip")],
)
def test_a_corrupt_checkpoint_is_refused_and_the_run_starts_over(tmp_path, method, condition, interrupt_after, pattern):
    spec = tiny_spec(method, condition).to_dict()
    checkpoint_dir = tmp_path / "checkpoint"
    with pytest.raises(Interrupt):
        execute_run(spec, str(checkpoint_dir), checkpoint_interval_s=0.0, progress=interrupting_progress(interrupt_after, []))
    (saved,) = checkpoint_dir.glob(pattern)
    saved.write_bytes(saved.read_bytes()[:100])  # truncated
    lines: list[str] = []
    result = execute_run(spec, str(checkpoint_dir), checkpoint_interval_s=0.0, progress=lines.append)
    assert any("cannot resume" in line and "starting over" in line for line in lines)
    assert result["timing"]["resumed_from_step"] is None
    straight = execute_run(spec, None, progress=lambda line: None)
    assert without_wall_time(result["records"]) == without_wall_time(straight["records"])


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"method": "td3"}, "unknown method"),
        ({"condition": "broken_arm"}, "unknown condition"),
        ({"eval_every": 75}, "multiple of the episode length"),
        ({"normal_steps": 120}, "normal_steps must be a positive multiple of eval_every"),
        ({"fault_steps": 0}, "fault_steps must be a positive multiple"),
        ({"flownets_config": None}, "flownets_config is required"),
        ({"seed": -1}, "seed must be an integer >= 0"),
        # A budget that ends inside the warm-up would report uniform actions as the trained method.
        ({"flownets_config": flownets_spec_config(TINY_FLOWNETS.replace(warmup_steps=200), "winflownets", 0)},
         r"warm-up \(200 env steps of uniform actions\) does not end before the normal phase's 200 steps"),
    ],
)
def test_bad_run_specs_are_refused(changes, message):
    values = {**tiny_spec("winflownets").to_dict(), **changes}
    with pytest.raises(ValueError, match=message):
        RunSpec.from_dict(values)


def test_a_stored_spec_without_a_probe_field_is_the_same_run_and_without_a_method_field_another():
    spec = tiny_spec("winflownets")
    stored = spec.to_dict()
    assert spec.matches(stored)
    without_probe = {**stored, "flownets_config": {k: v for k, v in stored["flownets_config"].items() if k != "flow_weight_projection"}}
    assert spec.matches(without_probe)  # a probe added to the code later: at its default the method is the same
    without_method_field = {**stored, "flownets_config": {k: v for k, v in stored["flownets_config"].items() if k != "flow_beta"}}
    assert not spec.matches(without_method_field)
    assert not spec.matches({**stored, "flownets_config": {**stored["flownets_config"], "flow_heads": 2}})
    assert not spec.matches(None) and tiny_spec("sac").matches(tiny_spec("sac").to_dict())


def test_a_checkpoint_from_before_a_probe_field_existed_resumes(tmp_path):
    import json

    spec = tiny_spec("winflownets").to_dict()
    checkpoint_dir = tmp_path / "checkpoint"
    with pytest.raises(Interrupt):
        execute_run(spec, str(checkpoint_dir), checkpoint_interval_s=0.0, progress=interrupting_progress(4, []))
    state_path = checkpoint_dir / "state.json"
    state = json.loads(state_path.read_text())
    del state["spec"]["flownets_config"]["flow_weight_projection"]  # as written by code from before that probe
    state_path.write_text(json.dumps(state))
    lines: list[str] = []
    execute_run(spec, str(checkpoint_dir), checkpoint_interval_s=0.0, progress=lines.append)
    assert any("resuming from its checkpoint at step 100" in line for line in lines), lines[:5]
