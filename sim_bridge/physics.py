"""Reacher-v5 MuJoCo physics with faults applied to the live model (no ROS).

The model is gymnasium's own reacher.xml (loaded from the installed package, not copied), stepped
with Reacher-v5's frame_skip and reset exactly as Reacher-v5's reset_model, so a seed gives the same
states as gymnasium.make("Reacher-v5"). Faults edit the compiled model in place; the original
values are kept, so clearing a fault restores the model bit for bit.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium.envs.mujoco
import mujoco
import numpy as np
from gymnasium.utils import seeding

from sim_bridge.arm import (ARM_HEIGHT, CONTROL_PERIOD, FRAME_SKIP, JOINT_LIMITS, JOINT_NAMES, LINK_LENGTHS,
                            N_ACTUATORS, TIMESTEP)
from sim_bridge.faults import KNOBS, FaultSpec, validate_actuator_scale, validate_joint_range
from winflow_common.validation import finite_vector

MODEL_PATH = Path(gymnasium.envs.mujoco.__file__).resolve().parent / "assets" / "reacher.xml"


@dataclass(frozen=True)
class ArmState:
    """One read-out of the arm: arm joints only (the target's slide joints are not part of the arm)."""

    qpos: np.ndarray  # (2,) joint0, joint1 angle (rad)
    qvel: np.ndarray  # (2,) joint angular velocity (rad/s)
    joint_torque: np.ndarray  # (2,) torque the actuators applied to each joint (N m), qfrc_actuator
    fingertip: np.ndarray  # (3,) fingertip position in the world frame (m)
    target: np.ndarray  # (3,) target position in the world frame (m)
    time: float  # sim time (s); monotonic across resets, a reset takes one control step


def validate_action(action: Sequence[float] | np.ndarray, n_actuators: int) -> np.ndarray:
    """The action as a float64 vector, or ValueError saying why it cannot be applied (wrong length, NaN/inf)."""
    return finite_vector("action", action, n_actuators)


class ReacherPhysics:
    """The Reacher-v5 arm: seeded reset, one control step per step(), runtime faults."""

    JOINT_NAMES = JOINT_NAMES
    n_actuators = N_ACTUATORS
    control_dt = CONTROL_PERIOD

    def __init__(self, seed: int | None = None) -> None:
        self._model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
        self._data = mujoco.MjData(self._model)
        self._check_model()
        self._init_qpos = self._data.qpos.ravel().copy()
        self._init_qvel = self._data.qvel.ravel().copy()
        joint_ids = [self._model.joint(name).id for name in JOINT_NAMES]
        self._joint_ids = dict(zip(JOINT_NAMES, joint_ids))
        self._qpos_indices = self._model.jnt_qposadr[joint_ids].copy()
        self._dof_indices = self._model.jnt_dofadr[joint_ids].copy()
        self._fingertip_body = self._model.body("fingertip").id
        self._target_body = self._model.body("target").id
        self._ctrl_low, self._ctrl_high = self._model.actuator_ctrlrange.T.copy()
        # Originals of every model field a fault edits.
        self._original_gain = self._model.actuator_gainprm[:, 0].copy()
        self._original_range = self._model.jnt_range.copy()
        self._original_limited = self._model.jnt_limited.copy()
        self._actuator_scales = (1.0,) * self.n_actuators
        self._joint_ranges: dict[str, tuple[float, float] | None] = dict.fromkeys(JOINT_NAMES)
        self._np_random, _ = seeding.np_random(seed)
        self.reset()
        self._data.time = 0.0

    def _check_model(self) -> None:
        model = self._model
        problems = []
        if model.opt.timestep != TIMESTEP:
            problems.append(f"timestep {model.opt.timestep} != {TIMESTEP}")
        if model.nu != self.n_actuators:
            problems.append(f"{model.nu} actuators, expected {self.n_actuators}")
        for name, limits in JOINT_LIMITS.items():
            joint = model.joint(name)
            own = tuple(joint.range) if model.jnt_limited[joint.id] else None
            if own != limits:
                problems.append(f"{name} range {own}, expected {limits}")
        # The arm's kinematics (arm.link_points): body1 and the fingertip along x of their parents.
        offsets = [tuple(model.body(name).pos) for name in ("body0", "body1", "fingertip")]
        expected = [(0.0, 0.0, ARM_HEIGHT), (LINK_LENGTHS[0], 0.0, 0.0), (LINK_LENGTHS[1], 0.0, 0.0)]
        if not np.allclose(offsets, expected):
            problems.append(f"body offsets {offsets}, expected {expected}")
        if problems:
            raise RuntimeError(f"{MODEL_PATH} is not the Reacher-v5 model this code expects: {'; '.join(problems)}")

    @property
    def model(self) -> mujoco.MjModel:
        """The live model, for reading (rendering, tests); change it only through the fault methods."""
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The live simulation data, for reading."""
        return self._data

    def exceeds_torque_limit(self, action: np.ndarray) -> bool:
        """True when step() would clamp this (validated) action: some component outside the control range."""
        return bool(np.any(action < self._ctrl_low) or np.any(action > self._ctrl_high))

    @property
    def actuator_scales(self) -> tuple[float, ...]:
        """Current gain scale per actuator (1.0 = undamaged)."""
        return self._actuator_scales

    @property
    def joint_ranges(self) -> dict[str, tuple[float, float] | None]:
        """Current range per arm joint; None means the joint's own range (joint0: unlimited)."""
        return dict(self._joint_ranges)

    def reset(self, seed: int | None = None) -> ArmState:
        """New target and arm pose as Reacher-v5's reset_model; a seed reseeds as gymnasium's Env.reset.

        Faults stay applied; a joint sampled outside a reduced range is clamped into it.
        """
        if seed is not None:
            self._np_random, _ = seeding.np_random(seed)
        time = self._data.time + self.control_dt
        mujoco.mj_resetData(self._model, self._data)
        rng = self._np_random
        qpos = rng.uniform(low=-0.1, high=0.1, size=self._model.nq) + self._init_qpos
        while True:
            goal = rng.uniform(low=-0.2, high=0.2, size=2)
            if np.linalg.norm(goal) < 0.2:
                break
        qpos[-2:] = goal
        qvel = self._init_qvel + rng.uniform(low=-0.005, high=0.005, size=self._model.nv)
        qvel[-2:] = 0
        self._data.qpos[:] = qpos
        self._data.qvel[:] = qvel
        for joint in JOINT_NAMES:
            self._clamp_into_range(joint)
        mujoco.mj_forward(self._model, self._data)
        self._data.time = time
        return self.state()

    def step(self, action: Sequence[float] | np.ndarray) -> ArmState:
        """One control step (frame_skip physics steps) with normalised torques clamped to [-1, 1].

        ValueError on a wrong-length or non-finite action; the simulation is then left untouched.
        """
        ctrl = validate_action(action, self.n_actuators)
        self._data.ctrl[:] = np.clip(ctrl, self._ctrl_low, self._ctrl_high)
        mujoco.mj_step(self._model, self._data, nstep=FRAME_SKIP)
        return self.state()

    def state(self) -> ArmState:
        data = self._data
        return ArmState(
            qpos=data.qpos[self._qpos_indices].copy(),
            qvel=data.qvel[self._dof_indices].copy(),
            joint_torque=data.qfrc_actuator[self._dof_indices].copy(),
            fingertip=data.xpos[self._fingertip_body].copy(),
            target=data.xpos[self._target_body].copy(),
            time=float(data.time),
        )

    def set_actuator_scale(self, scales: Sequence[float]) -> None:
        """Scale each actuator's gain (1.0 restores it): the joint torque for a command scales exactly so."""
        scales = validate_actuator_scale(scales, self.n_actuators)
        # A motor's force is gain * ctrl (no bias, no dynamics) and its joint torque is gear * force,
        # so the gain is the one factor that scales the applied torque.
        self._model.actuator_gainprm[:, 0] = self._original_gain * np.asarray(scales)
        self._actuator_scales = scales

    def set_joint_range(self, joint: str, joint_range: Sequence[float] | None) -> None:
        """Limit a joint to [lo, hi]; None (or empty) restores its own range (joint0: unlimited).

        A joint outside the new range is moved into it with its velocity zeroed, so the soft limit
        constraint does not kick the arm.
        """
        validated = validate_joint_range(joint, joint_range)
        joint_id = self._joint_ids[joint]
        if validated is None:
            self._model.jnt_range[joint_id] = self._original_range[joint_id]
            self._model.jnt_limited[joint_id] = self._original_limited[joint_id]
        else:
            self._model.jnt_range[joint_id] = validated
            self._model.jnt_limited[joint_id] = True
        self._joint_ranges[joint] = validated
        if self._clamp_into_range(joint):
            mujoco.mj_forward(self._model, self._data)

    def set_knob(self, name: str, value: Sequence[float]) -> None:
        """Set one of faults.KNOBS (the sim node's parameter of that name) on the live model."""
        if name == "actuator_scale":
            self.set_actuator_scale(value)
        elif name.startswith("joint_range.") and name in KNOBS:
            self.set_joint_range(name.removeprefix("joint_range."), list(value) or None)
        else:
            raise ValueError(f"unknown knob {name!r}; knobs: {', '.join(KNOBS)}")

    def knob_values(self) -> dict[str, list[float]]:
        """Every knob's current value, as set_knob takes it (a joint's own range written out)."""
        values = {"actuator_scale": list(self._actuator_scales)}
        for joint, joint_range in self._joint_ranges.items():
            values[f"joint_range.{joint}"] = list(joint_range or JOINT_LIMITS[joint] or ())
        return values

    def apply_fault(self, spec: FaultSpec) -> None:
        """Put the model in the state of this fault (FaultSpec('none') clears every fault)."""
        for name, value in spec.knob_values().items():
            self.set_knob(name, value)

    def _clamp_into_range(self, joint: str) -> bool:
        """Move a joint outside its current range into it; True if qpos changed (mj_forward is then due).

        Only a real move (a clip) zeroes the joint velocity; turning an unlimited hinge by whole turns does not.
        """
        joint_id = self._joint_ids[joint]
        if not self._model.jnt_limited[joint_id]:
            return False
        lo, hi = self._model.jnt_range[joint_id]
        index = self._model.jnt_qposadr[joint_id]
        angle = self._data.qpos[index]
        if lo <= angle <= hi:
            return False
        if JOINT_LIMITS[joint] is None:
            # An unlimited hinge may have turned several times: the same pose nearest the range's
            # middle may already be inside it, and then nothing physical changes.
            turns = round(((lo + hi) / 2 - angle) / (2 * math.pi))
            angle += turns * 2 * math.pi
            self._data.qpos[index] = angle
            if lo <= angle <= hi:
                return True
        self._data.qpos[index] = min(max(angle, lo), hi)
        self._data.qvel[self._model.jnt_dofadr[joint_id]] = 0.0
        return True
