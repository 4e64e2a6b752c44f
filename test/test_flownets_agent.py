"""WINFlowNetsAgent: phases and variants, learning-rate ramp, input checks, seeding, actors, training switch."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from winflow_ros.env.gym_env import make_env
from winflow_ros.flownets import WINFlowNetsAgent, WINFlowNetsConfig
from winflow_ros.flownets.acting import select_action
from winflow_ros.flownets.trainer import evaluate, run_episode

SMALL = WINFlowNetsConfig(
    flow_hidden=16, retrieval_hidden=16, retrieval_layers=2, candidate_actions=64, flow_actions=4,
    flow_batch_episodes=2, flow_batch_size=32, flow_updates_per_episode=4, retrieval_batch_size=32,
    retrieval_updates_per_episode=2, buffer_capacity=5_000,
    warmup_steps=100, pretrain_steps=100, pretrain_updates=5,
)


def small(**changes) -> WINFlowNetsConfig:
    return SMALL.replace(**changes)


def parameters(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(first: list[torch.Tensor], second: list[torch.Tensor]) -> bool:
    return all(torch.equal(a, b) for a, b in zip(first, second, strict=True))


def test_winflownets_warmup_then_dual_with_ramped_retrieval_lr():
    config = small(warmup_steps=120, retrieval_lr_start=1e-5, retrieval_lr=1e-3)
    agent = WINFlowNetsAgent(config, 10, 2)
    env = make_env(seed=0)
    assert (agent.phase, agent.retrieval_lr) == ("warmup", 1e-5)
    flow_before = parameters(agent.flow)
    results = [run_episode(env, agent) for _ in range(4)]
    # Episodes of 50 steps: the switch comes at the first episode end at or past 120 steps (150).
    assert [r.phase for r in results] == ["warmup", "warmup", "warmup", "dual"]
    assert agent.phase == "dual" and agent.env_steps == 200 and agent.episodes == 4
    # The ramp uses the step count at each episode's start: 0, 50, 100 of 120 steps.
    expected = [1e-5 + (1e-3 - 1e-5) * steps / 120 for steps in (0, 50, 100)]
    assert [r.losses["retrieval_lr"] for r in results[:3]] == pytest.approx(expected)
    assert results[3].losses["retrieval_lr"] == agent.retrieval_lr == pytest.approx(1e-3)  # dual: retrieval_lr
    assert [r.losses["flow_loss"] is None for r in results] == [True, True, True, False]
    assert all(r.losses["retrieval_loss"] is not None for r in results)
    assert not same(flow_before, parameters(agent.flow))


def test_warmup_actions_are_uniform_and_f_is_untouched():
    agent = WINFlowNetsAgent(small(warmup_steps=10_000), 10, 2)
    env = make_env(seed=1)
    flow_before, retrieval_before = parameters(agent.flow), parameters(agent.retrieval)
    obs, _ = env.reset(seed=1)
    actions = np.array([agent.act(obs) for _ in range(4000)])
    assert actions.dtype == np.float32 and actions.shape == (4000, 2)
    assert np.all(np.abs(actions) <= 1.0)
    histogram, _ = np.histogram(actions[:, 0], bins=4, range=(-1, 1))
    assert np.all(np.abs(histogram - 1000) < 150)  # uniform: 1000 per quarter, a few sigma
    for _ in range(2):
        run_episode(env, agent)
    assert same(flow_before, parameters(agent.flow))
    assert not same(retrieval_before, parameters(agent.retrieval))


def test_v1_trains_both_networks_from_the_first_episode():
    agent = WINFlowNetsAgent(small(variant="winflownets_v1"), 10, 2)
    assert agent.phase == "dual" and agent.retrieval_lr == SMALL.retrieval_lr
    result = run_episode(make_env(seed=0), agent)
    assert result.phase == "dual" and result.losses["flow_loss"] is not None and result.losses["retrieval_loss"] is not None


def test_cflownets_pretrains_g_on_its_own_data_then_freezes_it():
    agent = WINFlowNetsAgent(small(variant="cflownets", pretrain_steps=100, pretrain_updates=7), 10, 2)
    env = make_env(seed=0)
    results = [run_episode(env, agent) for _ in range(2)]
    assert [r.phase for r in results] == ["pretrain", "pretrain"]
    assert results[0].losses["retrieval_loss"] is None and results[1].losses["retrieval_loss"] is not None
    # Pretrain transitions are G's data, not F's experience, and not counted as env steps.
    assert (agent.phase, agent.env_steps, agent.episodes, agent.pretrain_env_steps) == ("dual", 0, 0, 100)
    assert agent.retrieval_updates == 7 and agent.retrieval_frozen
    assert agent.retrieval_buffer.size == 100 and agent.flow_buffer.size == 0
    frozen = parameters(agent.retrieval)
    flow_before = parameters(agent.flow)
    later = [run_episode(env, agent) for _ in range(3)]
    assert all(r.losses["retrieval_loss"] is None and r.losses["flow_loss"] is not None for r in later)
    assert same(frozen, parameters(agent.retrieval))
    assert not same(flow_before, parameters(agent.flow))
    assert agent.env_steps == 150 and agent.flow_buffer.size == 150 and agent.retrieval_buffer.size == 100


def test_v2_keeps_g_on_the_warmup_buffer_and_f_on_its_own():
    agent = WINFlowNetsAgent(small(variant="winflownets_v2", warmup_steps=100), 10, 2)
    env = make_env(seed=0)
    for _ in range(2):
        run_episode(env, agent)
    assert agent.phase == "dual" and agent.retrieval_buffer.size == 100 and agent.flow_buffer.size == 0
    warmup_data = agent.retrieval_buffer.obs[:100].copy()
    for _ in range(2):
        result = run_episode(env, agent)
        assert result.losses["flow_loss"] is not None and result.losses["retrieval_loss"] is not None
    assert agent.retrieval_buffer.size == 100 and agent.flow_buffer.size == 100
    assert agent.retrieval_buffer is not agent.flow_buffer
    assert np.array_equal(agent.retrieval_buffer.obs[:100], warmup_data)
    assert agent.buffer_size == 200


def test_shared_buffer_for_winflownets():
    agent = WINFlowNetsAgent(small(warmup_steps=50), 10, 2)
    for _ in range(2):
        run_episode(make_env(seed=0), agent)
    assert agent.retrieval_buffer is agent.flow_buffer and agent.buffer_size == 100


def test_same_seed_same_training_and_different_seed_differs():
    def train(seed: int) -> list[torch.Tensor]:
        agent = WINFlowNetsAgent(small(seed=seed, warmup_steps=50), 10, 2)
        env = make_env(seed=3)
        for episode in range(3):
            run_episode(env, agent, seed=episode)
        return parameters(agent.flow) + parameters(agent.retrieval)

    assert same(train(5), train(5))
    assert not same(train(5), train(6))


def test_matmul_precision_applies_to_the_agent_only_and_changes_little():
    """bf16 factors (float32 sums) move the weights slightly, never the process's own setting."""
    settings = torch.backends.mkldnn.matmul
    before = settings.fp32_precision

    def train(precision: str) -> list[torch.Tensor]:
        agent = WINFlowNetsAgent(small(seed=5, warmup_steps=50, matmul_precision=precision), 10, 2)
        env = make_env(seed=3)
        for episode in range(3):
            run_episode(env, agent, seed=episode)
            assert settings.fp32_precision == before  # restored after every update and action
        return parameters(agent.flow) + parameters(agent.retrieval)

    exact, reduced = train("ieee"), train("bf16")
    for a, b in zip(exact, reduced, strict=True):
        assert torch.allclose(a, b, rtol=0.05, atol=5e-3)
    assert same(exact, train("ieee"))


def test_evaluation_does_not_shift_the_training_stream():
    def train(evaluate_between: bool) -> list[torch.Tensor]:
        agent = WINFlowNetsAgent(small(warmup_steps=50), 10, 2)
        env = make_env(seed=3)
        for episode in range(3):
            run_episode(env, agent, seed=episode)
            if evaluate_between:
                evaluate(make_env(seed=9), agent, episodes=1, seed=9)
        return parameters(agent.flow)

    assert same(train(False), train(True))


def test_deterministic_action_is_the_argmax_over_candidates():
    # flow_beta 1: log F is F's output itself (exp_return scales log F by flow_beta); no LayerNorm, so the
    # weights set here are the whole function.
    agent = WINFlowNetsAgent(small(variant="winflownets_v1", candidate_actions=4096, flow_layers=1, flow_beta=1.0,
                                   flow_layer_norm=False), 10, 2)
    with torch.no_grad():  # log F(s, a) = 5 relu(a_0 + 2) + bias: grows with a_0
        agent.flow.action_in.weight.copy_(torch.tensor([[1.0, 0.0]] + [[0.0, 0.0]] * 15))
        agent.flow.state_in.weight.zero_()
        agent.flow.state_in.bias.copy_(torch.tensor([2.0] + [0.0] * 15))
        agent.flow.body[-1].weight.copy_(torch.tensor([[5.0] + [0.0] * 15]))
    obs = np.zeros(10)
    best = agent.act(obs, deterministic=True)
    assert best[0] > 0.98
    draws = np.array([agent.act(obs) for _ in range(300)])
    assert 0.5 < draws[:, 0].mean() < 0.98         # sampled in proportion to exp F: skewed, not the argmax
    agent.config = agent.config.replace(flow_beta=100.0)   # log F = 100 x output: a far sharper sampler
    sharp = np.array([agent.act(obs) for _ in range(300)])
    assert sharp[:, 0].mean() > 0.98


def _tent_peak_agent(**changes) -> WINFlowNetsAgent:
    """An agent whose F is -5 (|a_0 - 0.3| + |a_1 + 0.2|) in reward units: one peak, at (0.3, -0.2)."""
    agent = WINFlowNetsAgent(small(variant="winflownets_v1", flow_layers=1, flow_beta=1.0, flow_layer_norm=False,
                                   **changes), 10, 2)
    with torch.no_grad():
        agent.flow.state_in.weight.zero_()
        agent.flow.action_in.weight.copy_(torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]
                                                       + [[0.0, 0.0]] * 12))
        agent.flow.state_in.bias.copy_(torch.tensor([-0.3, 0.3, 0.2, -0.2] + [0.0] * 12))
        agent.flow.body[-1].weight.copy_(torch.tensor([[-5.0] * 4 + [0.0] * 12]))
    return agent


def test_greedy_refinement_searches_around_the_argmax_and_never_picks_a_worse_action():
    peak = np.array([0.3, -0.2])
    obs = np.zeros(10, np.float32)
    distances = {}
    for refine in (0, 256):
        agent = _tent_peak_agent(candidate_actions=16, greedy_refine_actions=refine)
        distances[refine] = np.array([np.abs(agent.act(obs, deterministic=True) - peak).sum() for _ in range(50)])
    # 16 candidates in [-1, 1]^2 are half a unit apart; 256 more within one spacing of the best land far closer.
    assert distances[256].mean() < 0.25 * distances[0].mean()
    agent = _tent_peak_agent(candidate_actions=16)
    for seed in range(20):  # the same first draws: the refined action is at least as good as the plain argmax
        plain = select_action(agent.flow, obs, 2, 16, 1.0, False, True, torch.Generator().manual_seed(seed), "ieee")
        refined = select_action(agent.flow, obs, 2, 16, 1.0, False, True, torch.Generator().manual_seed(seed), "ieee",
                                refine=8)
        assert np.abs(refined - peak).sum() <= np.abs(plain - peak).sum() + 1e-6
        assert np.all(np.abs(refined) <= 1.0)
    sampled = _tent_peak_agent(candidate_actions=16, greedy_refine_actions=256)
    unrefined = _tent_peak_agent(candidate_actions=16)
    # Training actions are draws from F over the M candidates, untouched by the greedy refinement.
    assert np.array_equal(np.array([sampled.act(obs) for _ in range(20)]), np.array([unrefined.act(obs) for _ in range(20)]))
    actor = sampled.make_actor()
    assert actor._refine == 256


def test_greedy_actions_take_the_average_of_f_and_the_actor_copies_it():
    agent = WINFlowNetsAgent(small(variant="winflownets_v1", greedy_average_rate=0.5), 10, 2)
    env = make_env(seed=0)
    for _ in range(2):
        run_episode(env, agent)
    assert agent.greedy_flow is agent.flow_update.average_flow
    assert not same(parameters(agent.greedy_flow), parameters(agent.flow))
    obs = np.zeros(10, np.float32)
    generator = torch.Generator()
    generator.set_state(agent._eval_rng.get_state())
    expected = select_action(agent.greedy_flow, obs, 2, agent.config.candidate_actions, agent.sampling_scale, False,
                             True, generator, agent.precision)
    assert np.array_equal(agent.act(obs, deterministic=True), expected)
    actor = agent.make_actor()
    assert same(parameters(actor._greedy), parameters(agent.greedy_flow))
    assert same(parameters(actor._flow), parameters(agent.flow))
    plain = WINFlowNetsAgent(small(variant="winflownets_v1"), 10, 2)
    plain_actor = plain.make_actor()
    assert plain.greedy_flow is plain.flow and plain_actor._greedy is plain_actor._flow


def test_bad_inputs_are_refused_and_change_nothing():
    agent = WINFlowNetsAgent(SMALL, 10, 2)
    good = np.zeros(10)
    for args in [
        (np.zeros(9), np.zeros(2), 0.0, good, False, 0.1),
        (good, np.array([np.nan, 0.0]), 0.0, good, False, 0.1),
        (good, np.array([1.5, 0.0]), 0.0, good, False, 0.1),
        (good, np.zeros(2), float("inf"), good, False, 0.1),
        (good, np.zeros(2), 0.0, good, "yes", 0.1),
        (good, np.zeros(2), 0.0, good, False, -1.0),
        (good, np.zeros(2), 0.0, np.full(10, np.inf), False, 0.1),
    ]:
        with pytest.raises(ValueError):
            agent.observe(*args)
    assert agent.buffer_size == 0 and agent.env_steps == 0
    with pytest.raises(ValueError, match="obs must have 10 values"):
        agent.act(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        agent.act(np.full(10, np.nan))
    with pytest.raises(ValueError, match="state_dim"):
        WINFlowNetsAgent(SMALL, 0, 2)


def test_observing_past_an_episode_end_needs_end_episode():
    agent = WINFlowNetsAgent(SMALL, 10, 2)
    obs = np.zeros(10)
    agent.observe(obs, np.zeros(2), -0.1, obs, True, 0.1)
    with pytest.raises(RuntimeError, match="end_episode"):
        agent.observe(obs, np.zeros(2), -0.1, obs, False, 0.1)
    agent.end_episode()
    agent.observe(obs, np.zeros(2), -0.1, obs, False, 0.1)
    assert agent.env_steps == 2


def test_set_training_false_acts_only():
    agent = WINFlowNetsAgent(small(warmup_steps=50), 10, 2)
    env = make_env(seed=0)
    run_episode(env, agent)
    obs = np.zeros(10)
    agent.observe(obs, np.zeros(2), -0.1, obs, False, 0.1)  # an episode in progress ...
    agent.set_training(False)                               # ... is dropped, not closed
    before = (agent.buffer_size, agent.env_steps, agent.episodes, parameters(agent.flow), parameters(agent.retrieval))
    agent.observe(obs, np.zeros(2), -0.1, obs, True, 0.1)
    losses = agent.end_episode()
    assert losses["flow_loss"] is None and losses["retrieval_loss"] is None
    run_episode(env, agent, training=True)
    after = (agent.buffer_size, agent.env_steps, agent.episodes, parameters(agent.flow), parameters(agent.retrieval))
    assert before[:3] == (50, 51, 1) and after[:3] == before[:3]
    assert same(before[3], after[3]) and same(before[4], after[4])
    agent.set_training(True)
    run_episode(env, agent)
    assert agent.flow_buffer.episodes == 2 and agent.buffer_size == 100
    with pytest.raises(ValueError, match="bool"):
        agent.set_training(1)


def test_actor_acts_on_its_own_copy_until_synced():
    agent = WINFlowNetsAgent(small(variant="winflownets_v1"), 10, 2)
    actor = agent.make_actor()
    env = make_env(seed=0)
    obs, _ = env.reset(seed=0)
    copy_before = parameters(actor._flow)
    run_episode(env, agent)
    assert same(copy_before, parameters(actor._flow))                 # training did not touch the actor's network
    actor.sync_from(agent)
    assert same(parameters(actor._flow), parameters(agent.flow))
    assert actor.act(obs, deterministic=False).shape == (2,)
    # The actor's own generator: acting with it leaves the agent's stream where it was.
    twin = WINFlowNetsAgent(small(variant="winflownets_v1"), 10, 2)
    run_episode(make_env(seed=0), twin)
    for _ in range(10):
        actor.act(obs)
    assert np.array_equal(agent.act(obs), twin.act(obs))


def test_actor_follows_the_phase():
    agent = WINFlowNetsAgent(small(warmup_steps=50), 10, 2)
    actor = agent.make_actor()          # taken in warm-up
    run_episode(make_env(seed=0), agent)
    assert agent.phase == "dual"
    with torch.no_grad():               # a sharp F: log F = 50 h_0, so its sampler is far from uniform
        agent.flow.body[-1].bias.fill_(0.0)
        agent.flow.body[-1].weight.zero_()
        agent.flow.body[-1].weight[0, 0] = 50.0
    obs = np.zeros(10)
    warm = np.array([actor.act(obs) for _ in range(400)])
    actor.sync_from(agent)
    dual = np.array([actor.act(obs) for _ in range(400)])
    assert warm.std(axis=0).min() > 0.5                   # uniform: std 1/sqrt(3)
    assert dual.std(axis=0).min() < 0.35                  # concentrated along the direction F rewards


def test_config_of_a_running_agent_changes_only_runtime_fields():
    agent = WINFlowNetsAgent(SMALL, 10, 2)
    agent.config = SMALL.replace(flow_actions=8, reward_temperature=0.5)
    assert agent.config.flow_actions == 8
    with pytest.raises(ValueError, match="flow_hidden cannot change"):
        agent.config = SMALL.replace(flow_hidden=32)
    assert agent.config.flow_hidden == SMALL.flow_hidden


def test_core_imports_neither_ros_nor_gymnasium():
    import subprocess
    import sys

    code = ("import sys, winflow_ros.flownets; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'gymnasium', 'rosbags') or m.endswith('_msgs')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_evaluate_reports_mean_and_std_of_deterministic_returns():
    agent = WINFlowNetsAgent(small(variant="winflownets_v1"), 10, 2)
    twin = WINFlowNetsAgent(small(variant="winflownets_v1"), 10, 2)
    mean, std = evaluate(make_env(), agent, episodes=3, seed=20)
    assert (mean, std) == evaluate(make_env(), twin, episodes=3, seed=20)   # seeded env and candidates
    assert mean < 0 and std > 0
    assert agent.env_steps == 0 and agent.buffer_size == 0
    with pytest.raises(ValueError, match="episodes"):
        evaluate(make_env(), agent, episodes=0)


def test_agent_detects_actuator_damage_from_g_and_reacts_on_recent_transitions(tmp_path):
    """G's error on each fresh dual episode feeds the fault monitor; a detection starts the reaction's batch plan."""
    # A G as the default's and a smaller F (about 20 s): G must be a usable inverse model of the arm.
    config = WINFlowNetsConfig(
        seed=4, flow_hidden=64, flow_updates_per_episode=10, flow_batch_size=64, candidate_actions=256,
        buffer_capacity=10_000, warmup_steps=1_000, matmul_precision="ieee",
        adapt_steps=1_000, adapt_recent_fraction=0.5, adapt_target_rate=0.05, adapt_retrieval_updates=20,
        greedy_average_rate=0.001, adapt_flow_reset="last",
    )
    agent = WINFlowNetsAgent(config, 10, 2)
    env = make_env(seed=4)
    while agent.env_steps < 5_000:
        run_episode(env, agent)
    assert agent.detections == []  # warm-up and 4000 dual steps on the intact arm: no alarm
    env.set_fault("actuator_damage")
    while not agent.detections and agent.env_steps < 6_000:
        run_episode(env, agent)
        if agent.detections:
            assert agent.last_detection == agent.detections[0]
            # The average of F restarted at the detection: it holds this episode's updates only.
            assert 0 < agent.flow_update.averaged_updates < agent.flow_updates
            assert agent.flow_update.averaged_updates == config.adapt_flow_updates_per_episode  # reacting
            # F's output layer was re-initialised at the detection: Adam's moments for it hold this episode's steps.
            steps = {name: int(agent.flow_update.optimizer.state[parameter]["step"])
                     for name, parameter in agent.flow.named_parameters()}
            output = f"body.{len(agent.flow.body) - 1}"
            assert {name: count for name, count in steps.items() if name.startswith(output)} == {
                f"{output}.weight": config.adapt_flow_updates_per_episode, f"{output}.bias": config.adapt_flow_updates_per_episode}
            assert {count for name, count in steps.items() if not name.startswith(output)} == {agent.flow_updates}
            assert agent.last_detection["flow_reset"] == "last"
    (detection,) = agent.detections
    assert detection["kind"] == "change" and detection["env_step"] - 5_000 <= 1_000
    assert 4_500 <= detection["change_step"] <= detection["env_step"]
    # Damage weakens every actuator: most transitions since the change no longer match what G knew of the arm.
    assert detection["changed_share"] == agent.monitor.changed and detection["changed_share"] > 0.5
    plan = agent.monitor.plan(agent.config, agent.env_steps, agent.flow_buffer.size)
    assert plan.recent_window == agent.env_steps - detection["change_step"]
    assert (plan.target_update_rate, plan.retrieval_updates) == (0.05, 20)
    # The fit of the action's effect since the change reads the quarter of the torque the damage left, and from
    # the change on F trains at the longer horizon that follows from it (its updates see it in their config).
    assert detection["authority"] == pytest.approx(0.25, abs=0.03)
    assert agent.monitor.discount(agent.config) == pytest.approx(1 - (1 - config.discount) * detection["authority"] ** 0.5)
    discounts, train = [], agent.flow_update.train
    agent.flow_update.train = lambda updates, config, *rest: discounts.append(config.discount) or train(updates, config, *rest)
    run_episode(env, agent)
    agent.config = agent.config.replace(adapt_horizon_power=0.0)
    run_episode(env, agent)
    assert discounts == [agent.monitor.discount(agent.config.replace(adapt_horizon_power=0.5)), config.discount]
    assert discounts[0] > config.discount == agent.config.discount
    del agent.flow_update.train
    # The reaction switched off at runtime: the same detection, uniform batches and the usual rates.
    agent.config = agent.config.replace(reaction=False)
    plan = agent.monitor.plan(agent.config, agent.env_steps, agent.flow_buffer.size)
    assert (plan.recent_window, plan.target_update_rate, plan.retrieval_updates) == (0, 0.005, 10)
    # Detections and the detector's state survive a checkpoint.
    agent.save(tmp_path / "agent.ckpt")
    loaded = WINFlowNetsAgent.load(tmp_path / "agent.ckpt")
    assert loaded.detections == agent.detections
    assert loaded.monitor.signals == agent.monitor.signals and len(agent.monitor.signals) >= 40
    assert loaded.monitor.state_dict()["change"] == agent.monitor.state_dict()["change"]
    assert loaded.monitor.reference is not None and loaded.monitor.changed == agent.monitor.changed
    assert np.array_equal(loaded.monitor.nominal_effect, agent.monitor.nominal_effect)


def test_auto_precision_is_bf16_only_where_the_cpu_has_native_bf16(tmp_path):
    from winflow_ros.flownets.networks import cpu_flags, resolve_precision

    assert resolve_precision("auto", frozenset({"avx2", "avx512f", "avx512_bf16"})) == "bf16"
    assert resolve_precision("auto", frozenset({"avx2", "amx_bf16"})) == "bf16"
    assert resolve_precision("auto", frozenset({"avx2", "avx512f"})) == "ieee"  # emulated bf16 costs twice float32
    assert resolve_precision("ieee", frozenset({"amx_bf16"})) == "ieee" and resolve_precision("bf16", frozenset()) == "bf16"
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse avx512_bf16\n\nprocessor\t: 1\nflags\t\t: fpu\n")
    assert cpu_flags(str(cpuinfo)) == {"fpu", "sse", "avx512_bf16"}
    assert cpu_flags(str(tmp_path / "missing")) == frozenset()
    agent = WINFlowNetsAgent(small(), 10, 2)
    assert agent.config.matmul_precision == "auto" and agent.precision in ("bf16", "ieee")


def test_ensemble_nstep_layer_norm_agent_trains_and_resumes_exactly(tmp_path):
    config = small(seed=2, warmup_steps=50, flow_heads=2, flow_nstep=3, flow_layer_norm=True)
    agent, env = WINFlowNetsAgent(config, 10, 2), make_env(seed=1)
    for episode in range(3):
        run_episode(env, agent, seed=episode)
    assert agent.flow_updates > 0 and len(agent.flow.flows) == 2
    agent.save(tmp_path / "agent.ckpt")
    resumed = WINFlowNetsAgent.load(tmp_path / "agent.ckpt")
    run_episode(make_env(seed=1), agent, seed=9)
    run_episode(make_env(seed=1), resumed, seed=9)
    assert same(parameters(agent.flow), parameters(resumed.flow))
    with pytest.raises(ValueError, match="flow_heads > 1 and flow_nstep > 1 need flow_reward"):
        small(flow_reward="exp_dense", flow_heads=2)
