"""The sim node's parameter table (sim_bridge/sim_parameters.py) without a graph: defaults, ranges, checks."""
from __future__ import annotations

import pytest
import yaml

from ros_helpers import REPO_ROOT
from sim_bridge.faults import KNOBS
from sim_bridge.sim_parameters import PARAMETERS, SETTINGS


def _flat(values: dict, prefix: str = "") -> dict:
    """A parameter file's nested names (joint_range: joint1:) as the node's dotted ones (joint_range.joint1)."""
    flat = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def test_config_sim_yaml_holds_every_parameter_with_its_default() -> None:
    config = _flat(yaml.safe_load((REPO_ROOT / "config" / "sim.yaml").read_text())["reacher_sim"]["ros__parameters"])
    assert {name: PARAMETERS[name].default for name in config} == config
    # A parameter file cannot hold an empty list: only those defaults are left out.
    assert [name for name in PARAMETERS if name not in config] == [
        name for name, parameter in PARAMETERS.items() if parameter.default == []]


def test_the_table_is_the_nodes_settings_then_one_parameter_per_fault_knob() -> None:
    assert list(PARAMETERS) == [parameter.name for parameter in SETTINGS] + list(KNOBS)
    for name, knob in KNOBS.items():
        assert PARAMETERS[name].default == list(knob.neutral)
        assert PARAMETERS[name].descriptor().additional_constraints == knob.constraints


def test_descriptors_carry_the_ranges() -> None:
    rate = PARAMETERS["rate_hz"].descriptor().floating_point_range[0]
    seed = PARAMETERS["seed"].descriptor().integer_range[0]
    assert (rate.from_value, rate.to_value) == (1.0, 1000.0)
    assert (seed.from_value, seed.to_value, seed.step) == (0, 2**31 - 1, 1)
    assert PARAMETERS["mode"].descriptor().floating_point_range == []


def test_checks_refuse_with_the_reason_and_accept_valid_values() -> None:
    for mode in ("lockstep", "realtime"):
        PARAMETERS["mode"].check(mode)
    with pytest.raises(ValueError, match="mode 'fast' is not one of lockstep, realtime"):
        PARAMETERS["mode"].check("fast")
    PARAMETERS["actuator_scale"].check([0.25, 1.0])
    with pytest.raises(ValueError, match=r"actuator_scale\[0\] = 0.0 is outside \(0, 1\]"):
        PARAMETERS["actuator_scale"].check([0.0, 1.0])
    assert PARAMETERS["seed"].check is None  # its range is the descriptor's, enforced by rclpy
