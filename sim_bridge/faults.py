"""Fault names, settings and their validation (no ROS, no MuJoCo).

The sim node, the fault injector, the Gymnasium env and the physics core all validate through
this module, so a bad fault setting is refused with the same readable reason everywhere.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Integral, Real

import numpy as np

from sim_bridge.arm import JOINT_LIMITS, JOINT_NAMES, N_ACTUATORS

FAULT_NAMES = ("none", "actuator_damage", "reduced_rom", "actuator_damage+reduced_rom")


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
            if isinstance(value, (list, np.ndarray)):
                object.__setattr__(self, field, tuple(value.tolist() if isinstance(value, np.ndarray) else value))

    @property
    def damages_actuators(self) -> bool:
        return self.name in ("actuator_damage", "actuator_damage+reduced_rom")

    @property
    def reduces_rom(self) -> bool:
        return self.name in ("reduced_rom", "actuator_damage+reduced_rom")

    def validate(self, n_actuators: int = N_ACTUATORS) -> None:
        """Raise FaultError with the reason if the name or any setting is invalid."""
        if self.name not in FAULT_NAMES:
            raise FaultError(f"unknown fault {self.name!r}; valid faults: {', '.join(FAULT_NAMES)}")
        if not _finite_real(self.scale) or not 0.0 < self.scale <= 1.0:
            raise FaultError(f"actuator_damage.scale = {self.scale!r} is outside (0, 1]")
        actuators = self.actuators if isinstance(self.actuators, tuple) else ()
        if not actuators:
            raise FaultError("actuator_damage.actuators is empty; give at least one actuator index")
        for index in actuators:
            if not isinstance(index, Integral) or isinstance(index, bool) or not 0 <= index < n_actuators:
                raise FaultError(
                    f"actuator_damage.actuators: {index!r} is not an actuator index in 0..{n_actuators - 1}"
                )
        if len(set(actuators)) != len(actuators):
            raise FaultError(f"actuator_damage.actuators has duplicates: {list(actuators)}")
        if not isinstance(self.joint_range, tuple) or not self.joint_range:
            raise FaultError("reduced_rom.range is empty; give [lo, hi]")
        validate_joint_range(self.joint, self.joint_range)

    def actuator_scales(self, n_actuators: int = N_ACTUATORS) -> tuple[float, ...]:
        """Gain scale per actuator under this fault (1.0 where undamaged)."""
        self.validate(n_actuators)
        damaged = self.actuators if self.damages_actuators else ()
        return tuple(float(self.scale) if index in damaged else 1.0 for index in range(n_actuators))

    def joint_ranges(self) -> dict[str, tuple[float, float] | None]:
        """Range per arm joint under this fault; None means the joint's own range (joint0: unlimited)."""
        self.validate()
        ranges: dict[str, tuple[float, float] | None] = dict.fromkeys(JOINT_NAMES)
        if self.reduces_rom:
            ranges[self.joint] = (float(self.joint_range[0]), float(self.joint_range[1]))
        return ranges

