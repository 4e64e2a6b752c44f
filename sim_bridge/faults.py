"""The fault catalogue: each fault, its settings, their checks and the arm knobs it sets (no ROS, no MuJoCo).

Everything else reads this table: the fault injector declares one parameter per setting and sends
a fault's knob values to the sim; the sim node declares one parameter per knob and the physics
applies it (ReacherPhysics.set_knob); the benchmark runs each one-effect fault as a condition.
Adding a fault over the existing knobs is a new EFFECTS / FAULTS entry here; a fault that needs a
new knob adds it to KNOBS here and its setter to ReacherPhysics. A bad setting is refused with the
same readable reason everywhere.
"""
from __future__ import annotations

import array
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np

from sim_bridge.arm import JOINT_LIMITS, JOINT_NAMES, N_ACTUATORS


class FaultError(ValueError):
    """A fault or fault setting that cannot be applied; the message is the reason for the caller."""


def _finite_real(value: object) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)


def validate_actuator_scale(values: Sequence[float], n_actuators: int = N_ACTUATORS) -> tuple[float, ...]:
    """Check one gain scale per actuator, each in (0, 1]; returns them as a tuple of floats."""
    values = tuple(values)
    if len(values) != n_actuators:
        raise FaultError(f"actuator_scale needs {n_actuators} values (one per actuator), got {len(values)}")
    for index, value in enumerate(values):
        if not _finite_real(value) or not 0.0 < value <= 1.0:
            raise FaultError(f"actuator_scale[{index}] = {value!r} is outside (0, 1]")
    return tuple(float(value) for value in values)


def validate_joint_range(joint: str, values: Sequence[float] | None) -> tuple[float, float] | None:
    """Check a joint range [lo, hi]; empty (or None) means the joint's own range (joint0: unlimited).

    A range may only narrow a limited joint's own range: the fault is a *reduced* range of motion.
    Returns (lo, hi), or None when that is the joint's own range (empty, or equal to it).
    """
    if joint not in JOINT_LIMITS:
        raise FaultError(f"unknown joint {joint!r}; valid joints: {', '.join(JOINT_NAMES)}")
    values = () if values is None else tuple(values)
    if not values:
        return None
    if len(values) != 2:
        raise FaultError(f"range of {joint} needs 2 values [lo, hi] (or none for its own range), got {len(values)}")
    lo, hi = values
    if not (_finite_real(lo) and _finite_real(hi)):
        raise FaultError(f"range of {joint} must be two finite numbers, got [{lo!r}, {hi!r}]")
    if not lo < hi:
        raise FaultError(f"range of {joint} is empty or inverted: [{lo}, {hi}] needs lo < hi")
    own = JOINT_LIMITS[joint]
    if own is not None and (lo < own[0] or hi > own[1]):
        raise FaultError(f"range of {joint} [{lo}, {hi}] must lie within its own range [{own[0]}, {own[1]}]")
    return None if (lo, hi) == own else (float(lo), float(hi))


@dataclass(frozen=True)
class Knob:
    """An arm setting a fault changes: a sim node parameter of the same name, a list of floats."""

    name: str
    neutral: tuple[float, ...]  # the intact arm's value
    description: str
    constraints: str
    check: Callable[[Sequence[float]], object]  # FaultError with the reason when a value cannot be set


def _own_range_text(joint: str) -> str:
    own = JOINT_LIMITS[joint]
    return "unlimited" if own is None else f"[{own[0]}, {own[1]}]"


KNOBS: dict[str, Knob] = {knob.name: knob for knob in (
    Knob("actuator_scale", (1.0,) * N_ACTUATORS, "gain scale per actuator (actuator damage fault), 1.0 = undamaged",
         f"{N_ACTUATORS} values, each in (0, 1]", validate_actuator_scale),
    *(Knob(f"joint_range.{joint}", tuple(JOINT_LIMITS[joint] or ()),
           f"range of {joint} in rad (reduced range of motion fault); empty = its own range ({_own_range_text(joint)})",
           "[] or [lo, hi] with lo < hi" + ("" if JOINT_LIMITS[joint] is None else f" inside {_own_range_text(joint)}"),
           lambda values, joint=joint: validate_joint_range(joint, values))
      for joint in JOINT_NAMES),
)}


@dataclass(frozen=True)
class Setting:
    """A setting of an effect: the fault injector's parameter `<effect>.<name>`, held in FaultSpec.<field>."""

    name: str
    field: str
    description: str
    constraints: str
    unit_interval: bool = False  # a float in (0, 1]: the ROS descriptor gets that range


@dataclass(frozen=True)
class Effect:
    """One way to break the arm: its settings, their check and the knob values it sets."""

    name: str
    settings: tuple[Setting, ...]
    check: Callable[[FaultSpec, int], None]  # FaultError with the reason if a setting is invalid
    knobs: Callable[[FaultSpec], dict[str, list[float]]]  # the knobs it changes, with their values
    # The inverse of `knobs`: the settings (FaultSpec fields) this effect shows in the knob values, or None
    # where its knobs are the intact arm's; FaultError where no setting of it gives these values.
    read: Callable[[Mapping[str, Sequence[float]]], dict[str, Any] | None]

    def parameter(self, setting: Setting) -> str:
        return f"{self.name}.{setting.name}"


def _check_actuator_damage(spec: FaultSpec, n_actuators: int) -> None:
    if not _finite_real(spec.scale) or not 0.0 < spec.scale <= 1.0:
        raise FaultError(f"actuator_damage.scale = {spec.scale!r} is outside (0, 1]")
    actuators = spec.actuators if isinstance(spec.actuators, tuple) else ()
    if not actuators:
        raise FaultError("actuator_damage.actuators is empty; give at least one actuator index")
    for index in actuators:
        if not isinstance(index, Integral) or isinstance(index, bool) or not 0 <= index < n_actuators:
            raise FaultError(f"actuator_damage.actuators: {index!r} is not an actuator index in 0..{n_actuators - 1}")
    if len(set(actuators)) != len(actuators):
        raise FaultError(f"actuator_damage.actuators has duplicates: {list(actuators)}")


def _read_actuator_damage(knobs: Mapping[str, Sequence[float]]) -> dict[str, Any] | None:
    scales = [float(value) for value in knobs["actuator_scale"]]
    damaged = tuple(index for index, value in enumerate(scales) if value != 1.0)
    if not damaged:
        return None
    if len({scales[index] for index in damaged}) > 1:
        raise FaultError(f"actuator_scale {scales}: actuator_damage gives every damaged actuator the same scale")
    return {"scale": scales[damaged[0]], "actuators": damaged}


def _read_reduced_rom(knobs: Mapping[str, Sequence[float]]) -> dict[str, Any] | None:
    narrowed = {joint: tuple(float(value) for value in knobs[f"joint_range.{joint}"]) for joint in JOINT_NAMES
                if validate_joint_range(joint, knobs[f"joint_range.{joint}"]) is not None}
    if not narrowed:
        return None
    if len(narrowed) > 1:
        raise FaultError(f"joint ranges of {', '.join(narrowed)} are narrowed: reduced_rom narrows one joint")
    [(joint, joint_range)] = narrowed.items()
    return {"joint": joint, "joint_range": joint_range}


def _check_reduced_rom(spec: FaultSpec, n_actuators: int) -> None:
    if not isinstance(spec.joint_range, tuple) or not spec.joint_range:
        raise FaultError("reduced_rom.range is empty; give [lo, hi]")
    validate_joint_range(spec.joint, spec.joint_range)


EFFECTS: dict[str, Effect] = {effect.name: effect for effect in (
    Effect(
        "actuator_damage",
        (Setting("scale", "scale", "gain factor of each damaged actuator (joint torque x scale)", "in (0, 1]",
                 unit_interval=True),
         Setting("actuators", "actuators", "indices of the damaged actuators",
                 f"distinct indices in 0..{N_ACTUATORS - 1}, at least one")),
        _check_actuator_damage,
        lambda spec: {"actuator_scale": [float(spec.scale) if index in spec.actuators else 1.0
                                         for index in range(N_ACTUATORS)]},
        _read_actuator_damage,
    ),
    Effect(
        "reduced_rom",
        (Setting("joint", "joint", "joint whose range of motion is reduced", " | ".join(JOINT_NAMES)),
         Setting("range", "joint_range", "reduced range [lo, hi] of reduced_rom.joint in rad",
                 "lo < hi, inside the joint's own range")),
        _check_reduced_rom,
        lambda spec: {f"joint_range.{spec.joint}": [float(value) for value in spec.joint_range]},
        _read_reduced_rom,
    ),
)}

# Each fault: the effects it combines ("none": the intact arm).
FAULTS: dict[str, tuple[str, ...]] = {
    "none": (),
    "actuator_damage": ("actuator_damage",),
    "reduced_rom": ("reduced_rom",),
    "actuator_damage+reduced_rom": ("actuator_damage", "reduced_rom"),
}
FAULT_NAMES: tuple[str, ...] = tuple(FAULTS)
# The injector's parameters: `fault`, then every effect's settings, each with its FaultSpec field.
FAULT_PARAMETERS: dict[str, str] = {"fault": "name", **{
    effect.parameter(setting): setting.field for effect in EFFECTS.values() for setting in effect.settings}}


@dataclass(frozen=True)
class FaultSpec:
    """A fault and all its settings; every setting is checked by validate(), whichever fault is active,
    so a bad setting is refused when it is set rather than later when its fault is switched on."""

    name: str = "none"
    scale: float = 0.25
    actuators: tuple[int, ...] = (0, 1)
    joint: str = "joint1"
    joint_range: tuple[float, float] = (-1.5, 1.5)

    def __post_init__(self) -> None:
        # Lists and arrays (as ROS parameters arrive) become tuples, so the spec stays hashable.
        for field in ("actuators", "joint_range"):
            value = getattr(self, field)
            if isinstance(value, (list, array.array, np.ndarray)):
                object.__setattr__(self, field, tuple(value.tolist() if isinstance(value, np.ndarray) else value))

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any]) -> FaultSpec:
        """The spec of fault injector parameter values (FAULT_PARAMETERS names; missing ones keep defaults)."""
        return cls(**{FAULT_PARAMETERS[name]: value for name, value in values.items() if name in FAULT_PARAMETERS})

    @classmethod
    def from_knob_values(cls, knobs: Mapping[str, Sequence[float]], base: FaultSpec | None = None) -> FaultSpec:
        """The fault the arm has, read back from its knob values (the sim's parameters): the inverse of knob_values.

        Settings of effects the arm does not show keep `base`'s values. FaultError where the values are no
        fault of the catalogue (e.g. two actuators damaged by different scales, set on the sim directly).
        """
        missing = sorted(set(KNOBS) - set(knobs))
        if missing:
            raise FaultError(f"knob values lack {', '.join(missing)}")
        for name, knob in KNOBS.items():
            knob.check(knobs[name])
        shown = {name: settings for name, effect in EFFECTS.items() if (settings := effect.read(knobs)) is not None}
        names = [name for name, effects in FAULTS.items() if set(effects) == set(shown)]
        if not names:
            raise FaultError(f"the arm shows the effects {', '.join(shown)}, which no fault of the catalogue combines")
        fields = {field: value for settings in shown.values() for field, value in settings.items()}
        spec = dataclasses.replace(base or cls(), name=names[0], **fields)
        spec.validate()
        return spec

    @property
    def effects(self) -> tuple[Effect, ...]:
        return tuple(EFFECTS[name] for name in FAULTS.get(self.name, ()))

    def validate(self, n_actuators: int = N_ACTUATORS) -> None:
        """Raise FaultError with the reason if the name or any setting is invalid."""
        if self.name not in FAULTS:
            raise FaultError(f"unknown fault {self.name!r}; valid faults: {', '.join(FAULT_NAMES)}")
        for effect in EFFECTS.values():
            effect.check(self, n_actuators)

    def parameter_values(self) -> dict[str, Any]:
        """Every fault injector parameter (FAULT_PARAMETERS) of this spec, tuples as lists: from_parameters' inverse."""
        values = {name: getattr(self, field) for name, field in FAULT_PARAMETERS.items()}
        return {name: list(value) if isinstance(value, tuple) else value for name, value in values.items()}

    def settings(self) -> dict[str, Any]:
        """The settings that matter for this fault, under their parameter names."""
        self.validate()
        values = self.parameter_values()
        return {effect.parameter(setting): values[effect.parameter(setting)]
                for effect in self.effects for setting in effect.settings}

    def knob_values(self) -> dict[str, list[float]]:
        """Every knob's value under this fault: the intact arm's, changed by the fault's effects."""
        self.validate()
        values = {name: list(knob.neutral) for name, knob in KNOBS.items()}
        for effect in self.effects:
            values.update(effect.knobs(self))
        return values

    def actuator_scales(self, n_actuators: int = N_ACTUATORS) -> tuple[float, ...]:
        """Gain scale per actuator under this fault (1.0 where undamaged)."""
        self.validate(n_actuators)
        return tuple(self.knob_values()["actuator_scale"])

    def joint_ranges(self) -> dict[str, tuple[float, float] | None]:
        """Range per arm joint under this fault; None means the joint's own range (joint0: unlimited)."""
        values = self.knob_values()
        return {joint: validate_joint_range(joint, values[f"joint_range.{joint}"]) for joint in JOINT_NAMES}
