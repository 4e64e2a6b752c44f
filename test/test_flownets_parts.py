"""The agent's parts on their own: the networks' two forward paths, the flow-reward table, the phase schedule, G's update
step, the reaction's sampling."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from winflow_ros.flownets import FLOW_REWARDS, WINFlowNetsConfig
from winflow_ros.flownets.adaptation import BatchPlan, FaultMonitor, detector_settings
from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.flow_update import FlowUpdate, emphasised_window
from winflow_ros.flownets.losses import FLOW_LOSSES
from winflow_ros.flownets.neighbours import StoredInputs
from winflow_ros.flownets import networks
from winflow_ros.flownets.networks import FlowEnsemble, FlowNetwork, RetrievalNetwork
from winflow_ros.flownets.phases import VARIANT_TABLE, PhaseSchedule
from winflow_ros.flownets.retrieval_update import RetrievalUpdate

CONFIG = WINFlowNetsConfig(warmup_steps=100, retrieval_batch_size=8, retrieval_lr_start=1e-4, retrieval_lr=3e-4)


def retrieval_update(buffer: EpisodeReplayBuffer) -> RetrievalUpdate:
    return RetrievalUpdate(RetrievalNetwork(3, 1, 8, 1), CONFIG.retrieval_lr_start, buffer, True,
                           np.random.default_rng(0), "ieee")


def filled_buffer(steps: int) -> EpisodeReplayBuffer:
    buffer = EpisodeReplayBuffer(100, 3, 1)
    for step in range(steps):
        buffer.add(np.full(3, step, np.float32), np.zeros(1, np.float32), -1.0, np.full(3, step + 1, np.float32),
                   0.5, step == steps - 1)
    buffer.close_episode()
    return buffer


def test_every_flow_reward_has_its_loss_class():
    assert set(FLOW_LOSSES) == set(FLOW_REWARDS)
    assert [name for name, loss in FLOW_LOSSES.items() if loss.soft] == ["exp_return"]
    config = WINFlowNetsConfig(flow_nstep=3)
    assert FLOW_LOSSES["exp_return"].log_flow_scale(config) == config.flow_beta
    assert FLOW_LOSSES["exp_return"].outflow_steps(config) == 3
    assert (FLOW_LOSSES["exp_dense"].log_flow_scale(config), FLOW_LOSSES["exp_dense"].outflow_steps(config)) == (1.0, 1)


def test_phase_schedule_routes_transitions_and_ends_the_warmup_at_an_episode_end():
    assert PhaseSchedule(VARIANT_TABLE["winflownets"], 0).phase == "dual"
    assert PhaseSchedule(VARIANT_TABLE["cflownets"], 100).collects_for_retrieval
    assert PhaseSchedule(VARIANT_TABLE["winflownets_v2"], 100).collects_for_retrieval
    schedule = PhaseSchedule(VARIANT_TABLE["winflownets"], 100)
    assert schedule.acts_uniformly and not schedule.collects_for_retrieval
    update = retrieval_update(filled_buffer(50))
    first = schedule.end_episode(CONFIG, 50, 0, 50, update)
    assert first["retrieval_lr"] == pytest.approx(1e-4) and first["retrieval_loss"] is not None
    assert schedule.phase == "warmup"
    second = schedule.end_episode(CONFIG, 100, 0, 50, update)
    assert second["retrieval_lr"] == pytest.approx(2e-4)   # halfway up the ramp at the episode's start
    assert schedule.phase == "dual" and update.lr == pytest.approx(3e-4)
    assert schedule.end_episode(CONFIG, 150, 0, 50, update) is None   # the dual phase's updates are the agent's
    with pytest.raises(ValueError, match="unknown phase"):
        schedule.load("cooldown")


def test_retrieval_update_trains_counts_and_freezes():
    assert retrieval_update(EpisodeReplayBuffer(10, 3, 1)).train(5, CONFIG) is None   # nothing stored yet
    update = retrieval_update(filled_buffer(20))
    before = [p.detach().clone() for p in update.retrieval.parameters()]
    assert update.train(3, CONFIG) > 0 and update.updates == 3
    assert not all(torch.equal(a, b) for a, b in zip(before, update.retrieval.parameters()))
    update.freeze()
    assert update.frozen and not any(p.requires_grad for p in update.retrieval.parameters())


def test_emphasised_replay_narrows_the_window_over_an_episodes_updates_and_keeps_its_floor():
    windows = [emphasised_window(100_000, 0.996, 5_000, update, 100) for update in range(100)]
    assert windows[0] == round(100_000 * 0.996 ** 10) and windows[-1] == 5_000
    assert all(later <= earlier for earlier, later in zip(windows, windows[1:]))
    assert emphasised_window(3_000, 0.996, 5_000, 99, 100) == 3_000   # never wider than the buffer
    assert emphasised_window(100_000, 1.0, 5_000, 99, 100) == 100_000  # eta 1: the whole buffer


def test_flow_batches_follow_the_emphasised_window_and_stay_uniform_without_it():
    buffer = filled_buffer(100)  # obs[0] of a transition is its index: the newest is 99
    plan = BatchPlan(0, 0.0, 0.0, "both", 0.005, 10, 10)

    def first_obs(config: WINFlowNetsConfig, update: int) -> np.ndarray:
        flow_update = FlowUpdate(FlowNetwork(3, 1, 8, 1), 1e-3, buffer, np.random.default_rng(0),
                                 torch.Generator(), "ieee")
        return flow_update._sample(config, plan, 1, update, 10).obs[:, 0, 0].numpy()

    emphasised = WINFlowNetsConfig(flow_batch_size=500, flow_recency=0.995, flow_recency_min=20)
    for update in range(10):
        window = emphasised_window(100, 0.995, 20, update, 10)
        drawn = first_obs(emphasised, update)
        assert drawn.min() >= 100 - window and len(np.unique(drawn)) > window // 2
    assert emphasised_window(100, 0.995, 20, 9, 10) == 20   # the last updates draw from the newest 20 only
    uniform = first_obs(WINFlowNetsConfig(flow_batch_size=500), 9)
    expected = buffer.sample_steps(500, np.random.default_rng(0)).obs[:, 0, 0]
    assert np.array_equal(uniform, expected)   # flow_recency 1: exactly the uniform sampler's stream


@pytest.mark.parametrize("stale_inflow", ["both", "observed"])
def test_after_the_reaction_f_draws_uniformly_and_marks_the_steps_before_the_change_for_their_inflow(stale_inflow):
    """BatchPlan after the reaction: no recent share in F's batches, so they are the uniform sampler's stream;
    with a stale inflow other than both they still carry which steps are older than the window."""
    buffer = filled_buffer(100)  # obs[0] of a transition is its index: the newest is 99
    plan = BatchPlan(30, 0.0, 0.5, stale_inflow, 0.005, 10, 10)
    flow_update = FlowUpdate(FlowNetwork(3, 1, 8, 1), 1e-3, buffer, np.random.default_rng(0), torch.Generator(), "ieee")
    batch = flow_update._sample(WINFlowNetsConfig(flow_batch_size=500), plan, 1, 0, 10)
    drawn = batch.obs[:, 0, 0].numpy()
    assert np.array_equal(drawn, buffer.sample_steps(500, np.random.default_rng(0)).obs[:, 0, 0])
    expected_stale = drawn < 70 if stale_inflow == "observed" else np.zeros_like(drawn, dtype=bool)
    assert np.array_equal(batch.stale[:, 0].numpy(), expected_stale)


def test_covers_is_the_nearest_distance_test_in_its_fast_form():
    from winflow_ros.flownets.neighbours import FAMILIAR_RATIO

    rng = np.random.default_rng(0)
    stored = StoredInputs(rng.normal(size=(2048, 11)) * np.linspace(0.1, 10.0, 11))
    queries = rng.normal(size=(512, 11)) * np.linspace(0.1, 10.0, 11) * 1.4
    exact = stored.nearest(queries)[0] <= FAMILIAR_RATIO
    assert 0.5 < exact.mean() < 1.0 and np.array_equal(stored.covers(queries), exact)


def test_familiar_stale_inflow_keeps_gs_parents_where_data_since_the_change_lies_near_the_child_state():
    """adapt_stale_inflow familiar: the newest 30 transitions (child states 71-100, one apart) cover a stale step's
    child state within FAMILIAR_RATIO (2) of their own spacing; farther stale steps keep their flag (observed only)."""
    from winflow_ros.flownets.flow_update import COVERING_STATES, _uncovered_stale

    buffer = filled_buffer(100)  # transition i: obs i, next_obs i + 1
    plan = BatchPlan(30, 0.0, 1.0, "familiar", 0.005, 10, 10)
    flow_update = FlowUpdate(FlowNetwork(3, 1, 8, 1), 1e-3, buffer, np.random.default_rng(0), torch.Generator(), "ieee")
    batch = flow_update._sample(WINFlowNetsConfig(flow_batch_size=500), plan, 1, 0, 10)
    assert buffer.newest_spread(30, 4)[0][:, 0].tolist() == [99, 89, 80, 70]   # evenly spaced, newest first
    gated = _uncovered_stale(batch, StoredInputs(buffer.newest_spread(30, COVERING_STATES)[2]))
    drawn, stale = batch.obs[:, 0, 0].numpy(), gated.stale[:, 0].numpy()
    assert np.array_equal(batch.stale[:, 0].numpy(), drawn < 70)
    assert stale[drawn <= 66].all() and not stale[drawn >= 69].any()
    before = flat_weights(flow_update.flow)
    assert flow_update.train(2, WINFlowNetsConfig(flow_batch_size=64), plan, RetrievalNetwork(3, 1, 8, 1)) > 0
    assert not torch.equal(before, flat_weights(flow_update.flow))


def group_norms(groups: list[list[torch.nn.Parameter]]) -> list[float]:
    return [float(torch.sqrt(sum((parameter.detach() ** 2).sum() for parameter in group))) for group in groups]


def test_weight_projection_keeps_each_layer_norms_input_layer_at_its_initial_norm_and_f_unchanged():
    buffer = filled_buffer(100)
    config = WINFlowNetsConfig(flow_layer_norm=True, flow_weight_projection=True, flow_batch_size=32, flow_lr=0.05)
    flow = FlowNetwork(3, 1, 8, 2, layer_norm=True)
    groups = flow.scale_free_groups()
    assert [len(group) for group in groups] == [3, 2]   # the split first layer, then the hidden Linear
    initial = group_norms(groups)
    update = FlowUpdate(flow, config.flow_lr, buffer, np.random.default_rng(0), torch.Generator().manual_seed(0), "ieee")
    plan = BatchPlan(0, 0.0, 0.0, "both", 0.005, 10, 10)
    retrieval = RetrievalNetwork(3, 1, 8, 1)
    state, action = torch.randn(64, 3), torch.rand(64, 1) * 2 - 1
    update.train(20, config.replace(flow_weight_projection=False), plan, retrieval)   # the norms drift
    drifted = group_norms(groups)
    assert max(abs(a - b) / b for a, b in zip(drifted, initial)) > 0.05
    before = flow(state, action).detach()
    update._project()
    assert torch.allclose(flow(state, action), before, atol=1e-4)   # LayerNorm cancels the scale
    update.train(20, config, plan, retrieval)
    projected = group_norms(groups)
    assert projected == pytest.approx(initial, rel=1e-5)
    with pytest.raises(ValueError, match="flow_weight_projection needs flow_layer_norm"):
        WINFlowNetsConfig(flow_layer_norm=False, flow_weight_projection=True)


def flat_weights(network: torch.nn.Module) -> torch.Tensor:
    return torch.cat([parameter.detach().flatten() for parameter in network.parameters()])


@pytest.mark.parametrize("rate", [0.25, 0.01])
def test_the_greedy_average_is_the_mean_of_fs_iterates_then_an_exponential_one_and_restarts_from_f(rate):
    buffer = filled_buffer(100)
    config = WINFlowNetsConfig(flow_batch_size=16, flow_lr=0.05)
    flow = FlowNetwork(3, 1, 8, 2)
    update = FlowUpdate(flow, config.flow_lr, buffer, np.random.default_rng(0), torch.Generator().manual_seed(0), "ieee",
                        average_rate=rate)
    plan = BatchPlan(0, 0.0, 0.0, "both", 0.005, 10, 10)
    retrieval = RetrievalNetwork(3, 1, 8, 1)
    iterates, expected = [], None
    for n in range(1, 9):
        update.train(1, config, plan, retrieval)
        iterates.append(flat_weights(flow))
        weight = max(rate, 1.0 / n)
        expected = iterates[-1] if expected is None else expected + weight * (iterates[-1] - expected)
    assert update.averaged_updates == 8
    assert torch.allclose(flat_weights(update.average_flow), expected, atol=1e-6)
    if rate == 0.01:   # below 1/8: the plain mean of the 8 iterates
        assert torch.allclose(flat_weights(update.average_flow), torch.stack(iterates).mean(0), atol=1e-6)
    assert not torch.allclose(flat_weights(update.average_flow), flat_weights(flow))
    update.restart_average()
    update.train(1, config, plan, retrieval)
    assert torch.equal(flat_weights(update.average_flow), flat_weights(flow))   # afresh from F
    assert FlowUpdate(flow, 0.1, buffer, np.random.default_rng(0), torch.Generator(), "ieee").average_flow is None


@pytest.mark.parametrize("layers", ["last", "all"])
def test_a_reset_reinitialises_fs_layers_from_its_seed_with_its_copies_and_adams_moments(layers):
    buffer = filled_buffer(100)
    config = WINFlowNetsConfig(flow_batch_size=16, flow_lr=0.05)
    plan, retrieval = BatchPlan(0, 0.0, 0.0, "both", 0.005, 10, 10), RetrievalNetwork(3, 1, 8, 1)

    def trained() -> FlowUpdate:
        torch.manual_seed(0)
        update = FlowUpdate(FlowEnsemble(3, 1, 8, 2, count=2, layer_norm=True), config.flow_lr, buffer,
                            np.random.default_rng(0), torch.Generator().manual_seed(0), "ieee", average_rate=0.1)
        update.train(5, config, plan, retrieval)
        return update

    update, twin = trained(), trained()
    before = {name: value.clone() for name, value in update.flow.state_dict().items()}
    update.reset(layers, seed=7)
    twin.reset(layers, seed=7)
    after = update.flow.state_dict()
    outputs = {f"flows.{member}.body.{len(update.flow.flows[member].body) - 1}.{part}"
               for member in (0, 1) for part in ("weight", "bias")}
    for name, value in after.items():
        reset = layers == "all" or name in outputs
        # LayerNorm re-initialises to ones and zeros, which Adam has moved away from in 5 steps.
        assert torch.equal(value, before[name]) != reset, name
        assert torch.equal(value, twin.flow.state_dict()[name])   # the same seed, the same weights
    for copy_of_flow in (update.target_flow, update.average_flow):
        assert torch.equal(flat_weights(copy_of_flow), flat_weights(update.flow))
    assert update.averaged_updates == 0
    moments = {id(parameter) for parameter in update.optimizer.state}
    reset_ids = {id(parameter) for name, parameter in update.flow.named_parameters() if layers == "all" or name in outputs}
    assert not moments & reset_ids
    assert len(moments) == (0 if layers == "all" else len(list(update.flow.parameters())) - len(reset_ids))
    update.train(1, config, plan, retrieval)   # Adam starts the reset weights' moments afresh
    assert all(int(update.optimizer.state[parameter]["step"]) == (1 if id(parameter) in reset_ids else 6)
               for parameter in update.flow.parameters())


def test_a_detection_reacts_and_resets_f_only_where_it_found_the_arm_changed():
    config = WINFlowNetsConfig(adapt_steps=5_000, adapt_flow_reset="last", adapt_react_min_change=0.1,
                               adapt_reset_min_change=0.2)
    monitor = FaultMonitor(detector_settings(config))
    monitor.reacting_from, monitor.reacting_until = 4_000, 9_000   # reacting to an earlier change

    def react(share: float | None, config: WINFlowNetsConfig = config) -> dict:
        record = {"kind": "change", "env_step": 12_050, "change_step": 12_000}
        if share is not None:
            record["changed_share"] = share
        monitor.react(record, config)
        return record

    # G still fits the arm: recorded, no reaction; the one in progress and its change point go on
    assert (react(0.03)["reacted"], react(0.03)["flow_reset"]) == (False, "none")
    assert (monitor.reacting_from, monitor.reacting_until) == (4_000, 9_000)
    # changed, but below the reset floor: a reaction from the new change point, F kept
    assert (react(0.15)["reacted"], react(0.15)["flow_reset"]) == (True, "none")
    assert (monitor.reacting_from, monitor.reacting_until) == (12_000, 17_050)
    assert react(0.3)["flow_reset"] == "last"
    assert react(0.3, config.replace(adapt_flow_reset="all"))["flow_reset"] == "all"
    assert react(0.3, config.replace(adapt_flow_reset="none"))["flow_reset"] == "none"
    assert react(None)["flow_reset"] == "last"   # not measured: counts as all changed
    monitor.reacting_from, monitor.reacting_until = None, 0
    off = react(0.9, config.replace(reaction=False))
    assert (off["reacted"], off["flow_reset"]) == (False, "none") and monitor.reacting_from is None
    assert react(0.9, config.replace(adapt_steps=0))["reacted"] and monitor.reacting_from is None   # F reset only


def test_the_reaction_widens_sampling_only_while_it_runs():
    config = WINFlowNetsConfig(adapt_sampling_temperature=4.0)
    monitor = FaultMonitor(detector_settings(config))
    assert monitor.sampling_scale(config, 100.0, 10) == 100.0
    monitor.reacting_from, monitor.reacting_until = 0, 50
    assert monitor.sampling_scale(config, 100.0, 10) == 25.0
    assert monitor.sampling_scale(config.replace(reaction=False), 100.0, 10) == 100.0
    assert monitor.sampling_scale(config, 100.0, 50) == 100.0


@pytest.mark.parametrize("layer_norm", [False, True])
@pytest.mark.parametrize("rows_per_pass", [4096, 16])  # 16: the outflow's rows go in slices
@pytest.mark.parametrize(("state_shape", "action_shape"), [
    ((1, 5), (64, 2)),          # acting: one state, M candidates
    ((8, 1, 5), (8, 33, 2)),    # the outflow's child edges
    ((8, 4, 5), (8, 4, 2)),     # one action per state
    ((8, 4, 5), (4, 2)),        # the state has more rows than the actions: the result outgrows them
    ((5,), (3, 2)),
])
def test_the_path_without_autograd_computes_what_the_autograd_path_does(layer_norm, rows_per_pass, state_shape,
                                                                         action_shape, monkeypatch):
    monkeypatch.setattr(networks, "ROWS_PER_PASS", rows_per_pass)
    torch.manual_seed(0)
    flow, retrieval = FlowNetwork(5, 2, 16, 2, layer_norm=layer_norm), RetrievalNetwork(5, 2, 16, 2)
    with torch.no_grad():  # LayerNorm weights away from their initial 1 and 0
        for parameter in flow.parameters():
            parameter.add_(torch.randn_like(parameter) * 0.3)
    state, action = torch.randn(state_shape), torch.rand(action_shape) * 2.0 - 1.0
    kept = state.clone(), action.clone()
    for network in (flow, retrieval):
        with torch.no_grad():
            fast = network(state, action)
        reference = network(state, action).detach()
        assert fast.shape == reference.shape == torch.broadcast_shapes(state_shape[:-1], action_shape[:-1]) + (
            () if network is flow else (5,))
        # Bitwise the same where the path only works in place; else the same up to float rounding (a layer
        # that takes out its LayerNorm's mean, slices of a matrix product).
        if (layer_norm and network is flow) or rows_per_pass < 4096:
            assert torch.allclose(fast, reference, rtol=1e-5, atol=1e-5)
        else:
            assert torch.equal(fast, reference)
    assert torch.equal(state, kept[0]) and torch.equal(action, kept[1])  # the inputs are never written
