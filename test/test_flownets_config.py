"""WINFlowNetsConfig: defaults file == dataclass, every field validated, dict/YAML round trips."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from winflow_ros.flownets import RUNTIME_FIELDS, WINFlowNetsConfig

DEFAULTS_FILE = Path(__file__).resolve().parents[1] / "config" / "winflownets.yaml"

# For every field: values it must refuse (a wrong type and, where it has one, a value outside its range).
BAD_VALUES = {
    "variant": ["winflownet", 3],
    "seed": [-1, 2**31, 1.5, "0", True],
    "flow_reward": ["dense", None],
    "flow_beta": [0.0, -1.0, float("nan")],
    "discount": [0.0, 1.01, "0.99"],
    "target_update_rate": [0.0, 1.5],
    "control_cost": [-0.1, None],
    "inflow_edges": ["parents", 1],
    "outflow_actions": [0, 2.5],
    "outflow_sampling": ["latin", 1, None],
    "outflow_local_actions": [-1, 2.5],
    "outflow_refine_actions": [-1, 0.5],
    "outflow_local_width": [0.0, 2.5, "wide"],
    "matmul_precision": ["fp16", "", 1],
    "reward_temperature": [0.0, -1.0, float("nan"), float("inf"), "0.1"],
    "sparse_reward_min": [0.0, 1.5, None],
    "flow_reward_scale": [0.0, -2.0],
    "flow_eps": [0.0, -1e-9],
    "candidate_actions": [0, 1.0, 1_000_001],
    "greedy_refine_actions": [-1, 2.5, 1_000_001],
    "greedy_average_rate": [-0.1, 1.5, "fast", float("nan")],
    "flow_actions": [0, 2.5],
    "flow_hidden": [0, "128"],
    "flow_layers": [0, 17],
    "flow_heads": [0, 17, 1.5],
    "flow_layer_norm": [1, "yes"],
    "flow_beta_tuning": [1, "true", None],
    "flow_target_entropy": [0.7, float("nan"), "-1"],
    "flow_beta_lr": [0.0, -1e-4, 1.5],
    "retrieval_hidden": [0, None],
    "retrieval_layers": [0, 17],
    "flow_lr": [0.0, 1.5, "3e-4"],
    "retrieval_lr": [0.0, 2.0],
    "retrieval_lr_start": [0.0, 2.0],
    "flow_batch": ["steps", None],
    "flow_batch_size": [0, 256.0],
    "flow_batch_episodes": [0, 3.0],
    "flow_updates_per_episode": [-1, False],
    "flow_nstep": [0, 51, 2.0],
    "flow_recency": [0.0, 1.5, -0.1],
    "flow_weight_projection": [1, "yes"],
    "flow_recency_min": [0, 1.5],
    "retrieval_batch_size": [0, 1e3],
    "retrieval_updates_per_episode": [-1],
    "buffer_capacity": [0, 10**9],
    "warmup_steps": [-1, 1.0],
    "pretrain_steps": [0],
    "pretrain_updates": [-1],
    "detector_threshold": [0, -1.0, float("nan")],
    "detector_drift": [0, 3.0, 5.0],
    "detector_signal": ["mean", 1, ""],
    "detector_min_share": [-0.1, 1.5, float("nan")],
    "detector_min_ratio": [-0.01, float("inf"), True],
    "detector_min_spread": [0.0, -0.1, float("nan"), "0.3"],
    "reaction": ["yes", 1, None],
    "adapt_steps": [-1, 0.5],
    "adapt_recent_fraction": [-0.1, 1.5],
    "adapt_recent_fraction_after": [-0.1, 1.5],
    "adapt_share_follows_change": ["yes", 1, None],
    "adapt_target_rate": [0, 1.5],
    "adapt_retrieval_updates": [-1, 2.0],
    "adapt_retrieval_recent_fraction": [-0.5, 2.0],
    "adapt_stale_inflow": ["all", True, ""],
    "adapt_sampling_temperature": [0.5, 0, 101.0],
    "adapt_horizon_power": [-0.1, 2.5],
    "adapt_flow_updates_per_episode": [-1, 1.5],
    "adapt_flow_reset": ["first", True, ""],
    "adapt_reset_min_change": [-0.1, 1.5, "high"],
    "adapt_react_min_change": [-0.1, 1.5, None],
}


def test_defaults_file_equals_dataclass_defaults():
    assert WINFlowNetsConfig.from_yaml(DEFAULTS_FILE) == WINFlowNetsConfig()
    # Every field is written out (not merely left to its default).
    import yaml

    assert set(yaml.safe_load(DEFAULTS_FILE.read_text())) == {f.name for f in dataclasses.fields(WINFlowNetsConfig)}


def test_defaults_file_is_generated_from_the_dataclass():
    """config/winflownets.yaml is defaults_yaml(): the dataclass is the one source of every default and its help."""
    from winflow_ros.flownets.config import defaults_yaml

    assert DEFAULTS_FILE.read_text() == defaults_yaml(), "stale: run python -m winflow_ros.nodes.policy_params"
    probes = set(WINFlowNetsConfig.probe_fields())
    assert probes and probes.isdisjoint(WINFlowNetsConfig.method_fields())
    assert probes | set(WINFlowNetsConfig.method_fields()) == {f.name for f in dataclasses.fields(WINFlowNetsConfig)}
    assert all(WINFlowNetsConfig.field_help().values())


def test_paper_preset_lists_every_field_and_is_the_additive_episode_setting():
    import yaml

    preset_file = DEFAULTS_FILE.parent / "winflownets_paper.yaml"
    assert set(yaml.safe_load(preset_file.read_text())) == {f.name for f in dataclasses.fields(WINFlowNetsConfig)}
    preset = WINFlowNetsConfig.from_yaml(preset_file)
    assert (preset.flow_reward, preset.flow_batch, preset.flow_actions, preset.warmup_steps) == ("exp_dense", "episodes", 32, 10_000)


def test_every_field_has_bad_values_listed():
    assert set(BAD_VALUES) == {f.name for f in dataclasses.fields(WINFlowNetsConfig)}


@pytest.mark.parametrize(("name", "value"), [(name, value) for name, values in BAD_VALUES.items() for value in values])
def test_bad_value_is_refused_naming_the_field(name, value):
    with pytest.raises(ValueError, match=rf"^{name} must be "):
        WINFlowNetsConfig(**{name: value})
    with pytest.raises(ValueError, match=name):
        WINFlowNetsConfig().replace(**{name: value})


def test_message_states_the_allowed_range():
    with pytest.raises(ValueError, match=r"flow_layers must be an int in \[1, 16\], got 0"):
        WINFlowNetsConfig(flow_layers=0)
    with pytest.raises(ValueError, match=r"reward_temperature must be a float in \(0, inf\)"):
        WINFlowNetsConfig(reward_temperature=0.0)
    with pytest.raises(ValueError, match=r"variant must be one of 'winflownets', 'cflownets'"):
        WINFlowNetsConfig(variant="sac")


def test_retrieval_lr_start_may_not_exceed_retrieval_lr():
    with pytest.raises(ValueError, match="retrieval_lr_start must be at most retrieval_lr"):
        WINFlowNetsConfig(retrieval_lr=1e-4, retrieval_lr_start=1e-3)


def test_int_accepted_for_float_field_and_stored_as_float():
    config = WINFlowNetsConfig(reward_temperature=1)
    assert config.reward_temperature == 1.0 and isinstance(config.reward_temperature, float)


def test_dict_round_trip_and_unknown_keys_refused():
    config = WINFlowNetsConfig(variant="cflownets", seed=7, flow_actions=8)
    assert WINFlowNetsConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown config field.*flow_action\\b"):
        WINFlowNetsConfig.from_dict({"flow_action": 3})
    with pytest.raises(ValueError, match="unknown config field.*colour"):
        config.replace(colour="red")
    with pytest.raises(ValueError, match="must be a mapping"):
        WINFlowNetsConfig.from_dict([("seed", 1)])


def test_a_record_of_before_the_rename_of_adapt_replace_stale_edges_reads_as_adapt_stale_inflow():
    """Checkpoints and run records written before the rename hold the bool; anything else is still refused."""
    record = WINFlowNetsConfig().to_dict()
    del record["adapt_stale_inflow"]
    for old, new in ((True, "retrieved"), (False, "both")):
        config = WINFlowNetsConfig.from_dict({**record, "adapt_replace_stale_edges": old})
        assert config.adapt_stale_inflow == new
    with pytest.raises(ValueError, match="unknown config field.*adapt_replace_stale_edges"):
        WINFlowNetsConfig.from_dict({"adapt_replace_stale_edges": "yes"})


def test_replace_is_a_validated_copy():
    base = WINFlowNetsConfig()
    changed = base.replace(variant="winflownets_v2", seed=3)
    assert (changed.variant, changed.seed) == ("winflownets_v2", 3)
    assert base == WINFlowNetsConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        base.seed = 4  # type: ignore[misc]


def test_yaml_partial_file_and_errors(tmp_path):
    partial = tmp_path / "partial.yaml"
    partial.write_text("variant: winflownets_v1\nflow_actions: 16\n")
    assert WINFlowNetsConfig.from_yaml(partial) == WINFlowNetsConfig(variant="winflownets_v1", flow_actions=16)
    bad = tmp_path / "bad.yaml"
    bad.write_text("flow_lr: -1.0\n")
    with pytest.raises(ValueError, match=r"bad.yaml: flow_lr must be a float in \(0, 1\]"):
        WINFlowNetsConfig.from_yaml(bad)
    broken = tmp_path / "broken.yaml"
    broken.write_text("flow_lr: [1, \n")
    with pytest.raises(ValueError, match="not valid YAML"):
        WINFlowNetsConfig.from_yaml(broken)
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="must be a mapping"):
        WINFlowNetsConfig.from_yaml(listing)


def test_field_rules_describe_every_field():
    rules = WINFlowNetsConfig.field_rules()
    assert set(rules) == {f.name for f in dataclasses.fields(WINFlowNetsConfig)}
    assert rules["candidate_actions"] == "an int in [1, 1000000]"
    assert RUNTIME_FIELDS <= set(rules)
