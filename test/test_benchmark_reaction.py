"""sac_reaction: SB3 SAC given a flow run's reaction at that run's detections (the honesty row of issue 18).

Real SB3 buffers and training, real MuJoCo, at tiny budgets.
"""
import json

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.buffers import ReplayBuffer

from winflow_ros.benchmark import cli
from winflow_ros.benchmark.reaction import ReactingReplayBuffer, output_layers, reset_output_layers
from winflow_ros.benchmark.runs import execute_chain, execute_run
from winflow_ros.benchmark.spec import ReplayReaction, RunSpec

NORMAL_STEPS, FAULT_STEPS, EVAL_EVERY = 200, 200, 50
DETECTED, CHANGE = 250, 210
REACTION = ReplayReaction(detections=((DETECTED, CHANGE),), steps=100, recent_fraction=0.5,
                          source="winflownets__actuator_damage__s0")


def spec(method: str, reaction: ReplayReaction | None = None) -> RunSpec:
    return RunSpec(method=method, condition="actuator_damage", seed=0, normal_steps=NORMAL_STEPS,
                   fault_steps=FAULT_STEPS, eval_every=EVAL_EVERY, eval_episodes=2, reaction=reaction)


STORED_REACTION = spec("sac_reaction", REACTION).to_dict()["reaction"]  # as a run JSON holds it


def filled_buffer(size: int) -> ReplayBuffer:
    space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    buffer = ReplayBuffer(1000, space, space, device="cpu")
    for index in range(size):  # the observation is the transition's index
        value = np.array([[float(index)]], np.float32)
        buffer.add(value, value, value, np.zeros(1), np.zeros(1), [{}])
    return buffer


def test_the_reaction_window_follows_the_latest_detection():
    reaction = ReplayReaction(detections=((300, 250), (900, 880)), steps=100, recent_fraction=0.5, source="x")
    assert [reaction.window(step) for step in (300, 301, 400, 401, 900, 901, 1000, 1001)] == \
        [None, (250, 0.5), (250, 0.5), None, None, (880, 0.5), (880, 0.5), None]
    # the flows' lasting share: from a reaction's end to the next detection
    lasting = ReplayReaction(detections=((300, 250), (900, 880)), steps=100, recent_fraction=0.5, source="x",
                             recent_fraction_after=0.25, resets=("last", "none"))
    assert [lasting.window(step) for step in (300, 400, 401, 900, 901, 1001)] == \
        [None, (250, 0.5), (250, 0.25), (250, 0.25), (880, 0.5), (880, 0.25)]
    assert lasting.reset_steps == {300: "last"}
    assert ReplayReaction(detections=((300, 250),), steps=100, recent_fraction=0.5, source="x",
                          resets=("none",)).resets == ()   # no reset anywhere: as a reaction stored before resets


def test_a_reacting_buffer_draws_its_share_from_the_window_and_otherwise_samples_as_sb3_does():
    plain = filled_buffer(260)
    reacting = ReactingReplayBuffer.from_buffer(plain, REACTION)
    np.random.seed(3)
    recent = reacting.sample(256).observations.numpy().ravel()  # pos 260: reacting after 250, window from 210
    assert np.sum(recent >= CHANGE) >= 128 and recent.max() < 260
    assert abs(np.mean(recent[:128] >= CHANGE) - 1.0) < 1e-9  # the first half: all from the window
    # Before the detection and after the reaction the batches are SB3's own, draw for draw.
    for size in (250, 351):
        before = filled_buffer(size)
        copy = ReactingReplayBuffer.from_buffer(before, REACTION)
        np.random.seed(5)
        expected = before.sample(64).observations.numpy()
        np.random.seed(5)
        assert np.array_equal(copy.sample(64).observations.numpy(), expected)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"reaction": None, "method": "sac_reaction"}, "required for sac_reaction and only for it"),
        ({"method": "sac"}, "required for sac_reaction and only for it"),
        ({"reaction": {**STORED_REACTION, "detections": [[150, 100]]}},
         r"must fall in the fault phase \[200, 400\]"),
        ({"reaction": {**STORED_REACTION, "detections": [[250, 260]]}},
         "0 <= change <= env step"),
        ({"reaction": {**STORED_REACTION, "steps": 0}}, "steps must be an integer >= 1"),
        ({"reaction": {**STORED_REACTION, "recent_fraction_after": 1.5}}, r"recent_fraction_after must be in \[0, 1\]"),
        ({"reaction": {**STORED_REACTION, "resets": ["last", "last"]}}, "one per detection"),
        ({"reaction": {**STORED_REACTION, "resets": ["half"]}}, "none, last or all"),
        ({"reaction": {"detections": []}}, "a reaction has the fields"),
        ({"condition": "normal", "fault_steps": 0}, "normal condition has none"),
    ],
)
def test_bad_reactions_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        RunSpec.from_dict({**spec("sac_reaction", REACTION).to_dict(), **changes})


def test_a_reacting_spec_round_trips_through_json_and_shares_plain_sacs_normal_phase():
    reacting = spec("sac_reaction", REACTION)
    stored = json.loads(json.dumps(reacting.to_dict()))
    assert RunSpec.from_dict(stored) == reacting and reacting.matches(stored)
    assert "reaction" not in spec("sac").to_dict()  # specs without one read as before
    assert set(STORED_REACTION) == {"detections", "steps", "recent_fraction", "source"}  # nor a lasting share or reset
    full = spec("sac_reaction", ReplayReaction(detections=((DETECTED, CHANGE),), steps=100, recent_fraction=0.5,
                                               source="x", recent_fraction_after=0.5, resets=("last",)))
    assert RunSpec.from_dict(json.loads(json.dumps(full.to_dict()))) == full
    assert reacting.normal_phase_key == spec("sac").normal_phase_key
    assert reacting.run_id == "sac_reaction__actuator_damage__s0"


def test_sac_with_the_reaction_is_plain_sac_until_the_detection_and_differs_after_it(tmp_path):
    plain, reacting = spec("sac"), spec("sac_reaction", REACTION)
    alone = execute_run(plain.to_dict(), None, progress=lambda line: None)
    chained = execute_chain([plain.to_dict(), reacting.to_dict()], [str(tmp_path / "a"), str(tmp_path / "b")],
                            progress=lambda line: None)
    assert chained[1]["timing"]["normal_phase_from"] == plain.run_id
    assert chained[1]["method_config"]["reaction"]["detections"] == [[DETECTED, CHANGE]]
    sac_records, reacting_records = (
        {(r["phase"], r["phase_step"]): r["eval_mean"] for r in result["records"]} for result in (alone, chained[1])
    )
    # Evaluations up to the detection (fault phase step 50 = env step 250) are plain SAC's; later ones are not.
    for key in [("normal", step) for step in range(0, 201, 50)] + [("fault", 0), ("fault", 50)]:
        assert reacting_records[key] == sac_records[key]
    assert any(reacting_records["fault", step] != sac_records["fault", step] for step in (100, 150, 200))


def test_the_cli_reads_the_reaction_from_a_flow_runs_json(tmp_path):
    runs = tmp_path / "flows" / "runs"
    runs.mkdir(parents=True)
    source = {"spec": {"normal_steps": 200, "fault_steps": 200,
                       "flownets_config": {"reaction": True, "adapt_steps": 100, "adapt_recent_fraction": 0.5}},
              "detections": [{"env_step": 150, "change_step": 120, "kind": "change"},
                             {"env_step": 250, "change_step": 210, "kind": "change"}]}
    (runs / "winflownets__actuator_damage__s0.json").write_text(json.dumps(source))
    assert cli.replayed_reaction(tmp_path / "flows", "actuator_damage", 0, 200, 200) == REACTION  # the false alarm left out
    with pytest.raises(ValueError, match="ran 200 \\+ 200 steps, this sweep 200 \\+ 100"):
        cli.replayed_reaction(tmp_path / "flows", "actuator_damage", 0, 200, 100)
    with pytest.raises(ValueError, match="cannot read the detections"):
        cli.replayed_reaction(tmp_path / "flows", "reduced_rom", 0, 200, 200)
    source["spec"]["flownets_config"]["reaction"] = False
    (runs / "winflownets__actuator_damage__s0.json").write_text(json.dumps(source))
    with pytest.raises(ValueError, match="did not react"):
        cli.replayed_reaction(tmp_path / "flows", "actuator_damage", 0, 200, 200)
    for argv in (["--methods", "sac_reaction", "--conditions", "actuator_damage"],
                 ["--methods", "sac", "--reaction-from", str(tmp_path)]):
        with pytest.raises(SystemExit):
            cli.main(["--out", str(tmp_path / "out"), *argv])


def test_sacs_reset_renews_only_its_output_layers_their_targets_and_adam_moments():
    import torch
    from stable_baselines3 import SAC

    from winflow_ros.env.gym_env import make_env

    torch.set_num_threads(1)
    model = SAC("MlpPolicy", make_env(seed=0), seed=0, device="cpu", learning_starts=10, buffer_size=1_000)
    model.learn(total_timesteps=60)
    before = {name: value.clone() for name, value in model.policy.state_dict().items()}
    renewed = {id(p) for layer in output_layers(model) for p in layer.parameters()}
    reset_output_layers(model, "last", 7)
    after = model.policy.state_dict()
    changed = {name for name in before if not torch.equal(before[name], after[name])}
    heads = {"actor.mu", "actor.log_std", "critic.qf0.4", "critic.qf1.4"}
    assert {name.rsplit(".", 1)[0] for name in changed if not name.startswith("critic_target")} == heads
    # the target critics restart from the reset critics, as F's copy restarts from the reset F
    assert all(torch.equal(c, t) for c, t in zip(model.critic.parameters(), model.critic_target.parameters()))
    for optimizer in (model.actor.optimizer, model.critic.optimizer):
        assert optimizer.state and not {id(p) for p in optimizer.state} & renewed
    again = SAC("MlpPolicy", make_env(seed=0), seed=0, device="cpu", learning_starts=10, buffer_size=1_000)
    again.learn(total_timesteps=60)
    reset_output_layers(again, "last", 7)
    assert all(torch.equal(a, b) for a, b in zip(model.policy.parameters(), again.policy.parameters()))  # seeded
    with pytest.raises(ValueError, match="last or all"):
        reset_output_layers(model, "none", 7)


def test_the_replayed_reset_makes_sac_differ_from_the_share_alone_only_after_the_detection(tmp_path):
    plain = spec("sac")
    share_only = spec("sac_reaction", REACTION)
    with_reset = spec("sac_reaction", ReplayReaction(detections=((DETECTED, CHANGE),), steps=100, recent_fraction=0.5,
                                                     source="x", resets=("last",)))
    results = [execute_chain([plain.to_dict(), reacting.to_dict()], [str(tmp_path / f"{name}a"), str(tmp_path / f"{name}b")],
                             progress=lambda line: None)[1] for name, reacting in (("s", share_only), ("r", with_reset))]
    share_records, reset_records = ({(r["phase"], r["phase_step"]): r["eval_mean"] for r in result["records"]}
                                    for result in results)
    for key in [("fault", 0), ("fault", 50)]:
        assert reset_records[key] == share_records[key]
    assert all(reset_records["fault", step] != share_records["fault", step] for step in (100, 150, 200))


def test_the_cli_replays_only_reacting_detections_with_the_flows_lasting_share_and_resets(tmp_path):
    runs = tmp_path / "flows" / "runs"
    runs.mkdir(parents=True)
    config = {"reaction": True, "adapt_steps": 100, "adapt_recent_fraction": 0.5, "adapt_recent_fraction_after": 0.5}
    source = {"spec": {"normal_steps": 200, "fault_steps": 200, "flownets_config": config},
              "detections": [{"env_step": 250, "change_step": 210, "kind": "change", "reacted": True, "flow_reset": "last"},
                             {"env_step": 300, "change_step": 290, "kind": "change", "reacted": False, "flow_reset": "none"}]}
    (runs / "winflownets__actuator_damage__s0.json").write_text(json.dumps(source))
    assert cli.replayed_reaction(tmp_path / "flows", "actuator_damage", 0, 200, 200) == ReplayReaction(
        detections=((DETECTED, CHANGE),), steps=100, recent_fraction=0.5, source="winflownets__actuator_damage__s0",
        recent_fraction_after=0.5, resets=("last",))
