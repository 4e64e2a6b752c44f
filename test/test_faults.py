"""Faults: FaultSpec validation, and their effect on the live MuJoCo model (real MuJoCo)."""
import math

import mujoco
import numpy as np
import pytest

from sim_bridge.faults import (
    FAULT_NAMES,
    FaultError,
    FaultSpec,
    validate_actuator_scale,
    validate_joint_range,
)
from sim_bridge.physics import ReacherPhysics

# MuJoCo's soft joint limit lets a joint that hits it at speed penetrate before it is pushed back.
# Measured for the default reduced range [-1.5, 1.5] under random bang-bang full torque (docs/sim.md):
# 0.27 rad in the 2000 steps of the test below, 0.32 rad worst over 6000 episodes of 50 steps.
OVERSHOOT_BOUND = 0.35  # rad


def model_arrays(physics: ReacherPhysics) -> dict[str, bytes]:
    """Every array of the compiled model, as bytes, for bit-exact comparison."""
    model = physics.model
    arrays = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        value = getattr(model, name)
        if isinstance(value, np.ndarray):
            arrays[name] = value.tobytes()
    return arrays


# ---------------------------------------------------------------- validation


def test_defaults_are_the_documented_ones_and_valid():
    spec = FaultSpec()
    assert (spec.name, spec.scale, spec.actuators, spec.joint, spec.joint_range) == (
        "none", 0.25, (0, 1), "joint1", (-1.5, 1.5)
    )
    for name in FAULT_NAMES:
        FaultSpec(name=name).validate()


@pytest.mark.parametrize(
    "settings, reason",
    [
        ({"name": "broken_arm"}, "unknown fault 'broken_arm'; valid faults: none, actuator_damage, reduced_rom"),
        ({"name": "reduced_rom+actuator_damage"}, "valid faults: .*actuator_damage\\+reduced_rom"),
        ({"scale": 0.0}, r"actuator_damage.scale = 0.0 is outside \(0, 1\]"),
        ({"scale": 1.5}, r"outside \(0, 1\]"),
        ({"scale": -0.25}, r"outside \(0, 1\]"),
        ({"scale": math.nan}, r"outside \(0, 1\]"),
        ({"scale": "0.5"}, r"outside \(0, 1\]"),
        ({"actuators": ()}, "actuators is empty"),
        ({"actuators": (2,)}, "2 is not an actuator index in 0..1"),
        ({"actuators": (-1,)}, "-1 is not an actuator index"),
        ({"actuators": (0.5,)}, "0.5 is not an actuator index"),
        ({"actuators": (True,)}, "True is not an actuator index"),
        ({"actuators": (1, 1)}, r"duplicates: \[1, 1\]"),
        ({"joint": "elbow"}, "unknown joint 'elbow'; valid joints: joint0, joint1"),
        ({"joint_range": ()}, r"reduced_rom.range is empty"),
        ({"joint_range": (1.0, 1.0)}, r"empty or inverted: \[1.0, 1.0\] needs lo < hi"),
        ({"joint_range": (1.0, -1.0)}, "empty or inverted"),
        ({"joint_range": (math.nan, 1.0)}, "two finite numbers"),
        ({"joint_range": (-1.0, math.inf)}, "two finite numbers"),
        ({"joint_range": (1.0,)}, "needs 2 values"),
        ({"joint_range": (-3.5, 1.0)}, r"must lie within its own range \[-3.0, 3.0\]"),
    ],
)
def test_fault_spec_refuses_with_a_reason(settings, reason):
    spec = FaultSpec(**{"name": "actuator_damage+reduced_rom", **settings})
    with pytest.raises(FaultError, match=reason):
        spec.validate()
    assert issubclass(FaultError, ValueError)


def test_every_setting_is_checked_whichever_fault_is_active():
    # A bad setting is refused when it is set, not later when its fault is switched on.
    with pytest.raises(FaultError, match="scale"):
        FaultSpec(name="none", scale=2.0).validate()
    with pytest.raises(FaultError, match="inverted"):
        FaultSpec(name="actuator_damage", joint_range=(1.0, 0.0)).validate()


def test_ros_arrays_become_tuples_and_specs_compare():
    spec = FaultSpec(name="reduced_rom", actuators=[1], joint_range=np.array([-1.0, 1.0]))
    assert spec.actuators == (1,) and spec.joint_range == (-1.0, 1.0)
    assert spec == FaultSpec(name="reduced_rom", actuators=(1,), joint_range=(-1.0, 1.0))
    assert hash(spec)


def test_actuator_scales_and_joint_ranges_per_fault():
    assert FaultSpec().actuator_scales(2) == (1.0, 1.0)
    assert FaultSpec().joint_ranges() == {"joint0": None, "joint1": None}
    assert FaultSpec("actuator_damage").actuator_scales(2) == (0.25, 0.25)
    assert FaultSpec("actuator_damage", scale=0.5, actuators=(1,)).actuator_scales(2) == (1.0, 0.5)
    assert FaultSpec("actuator_damage").joint_ranges() == {"joint0": None, "joint1": None}
    assert FaultSpec("reduced_rom").actuator_scales(2) == (1.0, 1.0)
    assert FaultSpec("reduced_rom").joint_ranges() == {"joint0": None, "joint1": (-1.5, 1.5)}
    assert FaultSpec("reduced_rom", joint="joint0", joint_range=(-1, 2)).joint_ranges() == {
        "joint0": (-1.0, 2.0),
        "joint1": None,
    }
    both = FaultSpec("actuator_damage+reduced_rom", scale=0.5)
    assert both.actuator_scales(2) == (0.5, 0.5)
    assert both.joint_ranges()["joint1"] == (-1.5, 1.5)
    with pytest.raises(FaultError, match="not an actuator index in 0..0"):
        FaultSpec("actuator_damage").actuator_scales(1)


@pytest.mark.parametrize("name", FAULT_NAMES)
@pytest.mark.parametrize("settings", [{}, {"scale": 0.5, "actuators": (1,), "joint": "joint1", "joint_range": (-1.0, 2.0)},
                                      {"scale": 0.1, "actuators": (0,), "joint": "joint0", "joint_range": (-2.0, 2.0)}])
def test_knob_values_read_back_give_the_fault_and_its_settings(name, settings):
    """A restarted fault injector adopts the sim's fault from the sim's knob parameters: the inverse of knob_values."""
    spec = FaultSpec(name=name, **settings)
    back = FaultSpec.from_knob_values(spec.knob_values())
    assert back.name == name and back.settings() == spec.settings()
    assert back.knob_values() == spec.knob_values()
    assert FaultSpec.from_parameters(spec.parameter_values()) == spec  # the injector's parameters of a spec


def test_knob_values_of_no_catalogue_fault_are_refused_with_a_reason():
    intact = FaultSpec().knob_values()
    with pytest.raises(FaultError, match="same scale"):
        FaultSpec.from_knob_values({**intact, "actuator_scale": [0.5, 0.25]})
    with pytest.raises(FaultError, match="narrows one joint"):
        FaultSpec.from_knob_values({**intact, "joint_range.joint0": [-1.0, 1.0], "joint_range.joint1": [-1.0, 1.0]})
    with pytest.raises(FaultError, match="lack joint_range.joint1"):
        FaultSpec.from_knob_values({"actuator_scale": [1.0, 1.0], "joint_range.joint0": []})
    with pytest.raises(FaultError, match="outside"):
        FaultSpec.from_knob_values({**intact, "actuator_scale": [0.0, 1.0]})
    assert FaultSpec.from_knob_values(intact) == FaultSpec()


def test_validate_actuator_scale_for_the_sim_node_parameter():
    assert validate_actuator_scale([0.25, 1.0], 2) == (0.25, 1.0)
    assert validate_actuator_scale(np.array([1, 1]), 2) == (1.0, 1.0)
    with pytest.raises(FaultError, match="needs 2 values .one per actuator., got 1"):
        validate_actuator_scale([0.5], 2)
    with pytest.raises(FaultError, match="needs 2 values"):
        validate_actuator_scale([], 2)
    for bad in (0.0, 1.01, -1.0, math.nan, math.inf):
        with pytest.raises(FaultError, match=r"actuator_scale\[1\] = .* is outside \(0, 1\]"):
            validate_actuator_scale([1.0, bad], 2)


def test_validate_joint_range_for_the_sim_node_parameters():
    assert validate_joint_range("joint0", []) is None  # unlimited
    assert validate_joint_range("joint1", []) is None  # its own range
    assert validate_joint_range("joint0", [-10.0, 10.0]) == (-10.0, 10.0)
    assert validate_joint_range("joint1", [-3.0, 3.0]) is None  # written out, its own range is still "own"
    assert validate_joint_range("joint1", (0, 1)) == (0.0, 1.0)
    with pytest.raises(FaultError, match="unknown joint 'joint2'"):
        validate_joint_range("joint2", [0.0, 1.0])
    with pytest.raises(FaultError, match="needs 2 values"):
        validate_joint_range("joint1", [0.0, 1.0, 2.0])
    with pytest.raises(FaultError, match="inverted"):
        validate_joint_range("joint0", [1.0, 0.0])
    with pytest.raises(FaultError, match="finite"):
        validate_joint_range("joint0", [math.nan, 0.0])
    with pytest.raises(FaultError, match="within its own range"):
        validate_joint_range("joint1", [-1.0, 3.1])


# ---------------------------------------------------------------- faults on the live model


def test_clearing_faults_restores_the_model_bit_for_bit():
    physics = ReacherPhysics(seed=0)
    original = model_arrays(physics)
    faults = [
        FaultSpec("actuator_damage", scale=0.3, actuators=(1,)),
        FaultSpec("reduced_rom", joint="joint0", joint_range=(-0.7, 0.2)),
        FaultSpec("actuator_damage+reduced_rom", scale=0.1, joint_range=(-0.5, 2.5)),
        FaultSpec("reduced_rom"),
    ]
    for spec in faults:
        physics.apply_fault(spec)
        assert model_arrays(physics) != original
        for _ in range(5):
            physics.step((1.0, -1.0))
    physics.apply_fault(FaultSpec("none"))
    assert model_arrays(physics) == original
    assert physics.actuator_scales == (1.0, 1.0)
    assert physics.joint_ranges == {"joint0": None, "joint1": None}

    # And the restored model behaves as one that was never faulted, to the bit.
    never_faulted = ReacherPhysics(seed=3)
    physics.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(100):
        action = rng.uniform(-1, 1, 2)
        a, b = physics.step(action), never_faulted.step(action)
        np.testing.assert_array_equal(a.qpos, b.qpos)
        np.testing.assert_array_equal(a.qvel, b.qvel)


def test_individual_setters_restore_too():
    physics = ReacherPhysics(seed=0)
    original = model_arrays(physics)
    physics.set_actuator_scale([0.7, 0.2])
    physics.set_joint_range("joint0", [-1.0, 1.0])
    physics.set_joint_range("joint1", (-2.0, 0.5))
    assert physics.model.jnt_limited[physics.model.joint("joint0").id]
    physics.set_actuator_scale([1.0, 1.0])
    physics.set_joint_range("joint0", [])
    physics.set_joint_range("joint1", None)
    assert model_arrays(physics) == original
    # The sim node may write joint1's own range out as [-3, 3]: the same model, reported as own range.
    physics.set_joint_range("joint1", (-2.0, 0.5))
    physics.set_joint_range("joint1", [-3.0, 3.0])
    assert model_arrays(physics) == original
    assert physics.joint_ranges == {"joint0": None, "joint1": None}


@pytest.mark.parametrize(
    "spec, scales",
    [
        (FaultSpec("actuator_damage"), (0.25, 0.25)),
        (FaultSpec("actuator_damage", scale=0.5, actuators=(1,)), (1.0, 0.5)),
        (FaultSpec("actuator_damage", scale=0.3, actuators=(0,)), (0.3, 1.0)),
    ],
)
def test_actuator_damage_scales_the_joint_torque(spec, scales):
    healthy, damaged = ReacherPhysics(seed=2), ReacherPhysics(seed=2)
    damaged.apply_fault(spec)
    rng = np.random.default_rng(1)
    for step in range(50):
        action = rng.uniform(-1.2, 1.2, 2)
        if step == 0:  # same command from the same state
            np.testing.assert_array_equal(healthy.state().qpos, damaged.state().qpos)
        full, weak = healthy.step(action).joint_torque, damaged.step(action).joint_torque
        np.testing.assert_allclose(weak, np.asarray(scales) * full, rtol=1e-15, atol=0)
        if scales == (0.25, 0.25):  # a power of two: exact
            np.testing.assert_array_equal(weak, 0.25 * full)
    assert not np.allclose(healthy.state().qpos, damaged.state().qpos)


def full_torque_excursion(physics: ReacherPhysics, steps: int, lo: float, hi: float, seed: int) -> tuple[float, float]:
    """(largest excursion of joint1 beyond [lo, hi], largest |q1|) under random bang-bang full torque."""
    rng = np.random.default_rng(seed)
    excursion, reach = -np.inf, 0.0
    for step in range(steps):
        if step % 50 == 0:
            physics.reset()
        q1 = physics.step(rng.choice([-1.0, 1.0], 2)).qpos[1]
        excursion = max(excursion, q1 - hi, lo - q1)
        reach = max(reach, abs(q1))
    return excursion, reach


def test_reduced_rom_keeps_joint1_in_range_plus_measured_overshoot():
    physics = ReacherPhysics(seed=1)
    physics.apply_fault(FaultSpec("reduced_rom"))
    excursion, reach = full_torque_excursion(physics, 2000, -1.5, 1.5, seed=1)
    assert 0.0 < excursion < OVERSHOOT_BOUND  # it does hit the limit, and overshoots by a bounded amount
    # The same torques without the fault take joint1 far beyond the reduced range.
    _, free_reach = full_torque_excursion(ReacherPhysics(seed=1), 2000, -1.5, 1.5, seed=1)
    assert free_reach > 2.5 > reach


def test_reduced_rom_settles_at_the_limit_under_constant_full_torque():
    physics = ReacherPhysics(seed=0)
    physics.apply_fault(FaultSpec("reduced_rom"))
    positions = [physics.step((0.0, 1.0)).qpos[1] for _ in range(200)]
    assert max(positions) - 1.5 < OVERSHOOT_BOUND
    # Once settled, only the soft limit's steady penetration under 200 N m remains (about 0.004 rad).
    assert 0.0 < positions[-1] - 1.5 < 0.01


def test_switching_to_a_reduced_range_clamps_without_a_kick():
    def arm_beyond_1_5() -> ReacherPhysics:
        physics = ReacherPhysics(seed=0)
        for _ in range(12):
            physics.step((0.0, 1.0))
        assert physics.state().qpos[1] > 2.5
        return physics

    physics = arm_beyond_1_5()
    joint0_velocity = physics.state().qvel[0]
    physics.apply_fault(FaultSpec("reduced_rom"))
    state = physics.state()
    assert state.qpos[1] == 1.5 and state.qvel[1] == 0.0
    assert state.qvel[0] == joint0_velocity  # the other joint is untouched
    np.testing.assert_allclose(physics.data.xpos[physics.model.body("fingertip").id], state.fingertip)
    for _ in range(10):
        state = physics.step((0.0, 0.0))
        assert abs(state.qvel[1]) < 1e-6 and -1.5 <= state.qpos[1] <= 1.5 + 1e-6

    # Control: the same range written into the model without clamping kicks the joint.
    raw = arm_beyond_1_5()
    raw.model.jnt_range[raw.model.joint("joint1").id] = (-1.5, 1.5)
    assert abs(raw.step((0.0, 0.0)).qvel[1]) > 10.0


def test_unlimited_joint0_is_turned_by_whole_turns_before_clamping():
    physics = ReacherPhysics(seed=0)
    physics.data.qpos[0] = 0.3 + 4 * math.pi  # two turns further: same pose as 0.3
    physics.data.qvel[0] = 0.5
    mujoco.mj_forward(physics.model, physics.data)
    before = physics.state()
    physics.set_joint_range("joint0", (-1.0, 1.0))
    after = physics.state()
    assert -1.0 <= after.qpos[0] <= 1.0
    assert after.qpos[0] == pytest.approx(0.3, abs=1e-12)
    assert after.qvel[0] == before.qvel[0]  # nothing physical changed, so the velocity is kept
    np.testing.assert_allclose(after.fingertip, before.fingertip, atol=1e-12)


def test_faults_survive_reset_and_reset_pose_respects_the_range():
    physics = ReacherPhysics(seed=0)
    physics.apply_fault(FaultSpec("actuator_damage+reduced_rom", joint_range=(0.5, 1.0)))
    for seed in range(5):
        state = physics.reset(seed=seed)
        assert 0.5 <= state.qpos[1] <= 1.0  # reset samples q1 in [-0.1, 0.1]: clamped into the range
        assert state.qvel[1] == 0.0
        np.testing.assert_array_equal(physics.step((1.0, 1.0)).joint_torque, [50.0, 50.0])
    assert physics.actuator_scales == (0.25, 0.25)
    assert physics.joint_ranges["joint1"] == (0.5, 1.0)


def test_combined_fault_has_both_effects():
    physics = ReacherPhysics(seed=5)
    physics.apply_fault(FaultSpec("actuator_damage+reduced_rom"))
    excursion, _ = full_torque_excursion(physics, 500, -1.5, 1.5, seed=2)
    assert excursion < OVERSHOOT_BOUND
    np.testing.assert_array_equal(physics.step((1.0, -1.0)).joint_torque, [50.0, -50.0])


def test_refused_fault_changes_nothing():
    physics = ReacherPhysics(seed=0)
    physics.apply_fault(FaultSpec("actuator_damage", scale=0.5))
    before = model_arrays(physics)
    state = physics.state()
    for bad in (
        FaultSpec("reduced_rom", scale=0.0),
        FaultSpec("reduced_rom", joint_range=(2.0, 1.0)),
        FaultSpec("teleport"),
    ):
        with pytest.raises(FaultError):
            physics.apply_fault(bad)
    with pytest.raises(FaultError):
        physics.set_actuator_scale([0.5])
    with pytest.raises(FaultError):
        physics.set_joint_range("joint1", [0.0, math.nan])
    assert model_arrays(physics) == before
    np.testing.assert_array_equal(physics.state().qpos, state.qpos)
    assert physics.actuator_scales == (0.5, 0.5)
