"""ReacherFaultEnv: Reacher-v5 as a Gymnasium env over ReacherPhysics, with faults (no ROS).

Without a fault it returns the observations and rewards of gymnasium.make("Reacher-v5") for the same
seed and actions, including its 50-step time limit. Faults are chosen at reset (options={"fault": ...})
or switched mid-run with set_fault(), as the fault protocol does: train on the normal arm, then keep
going under the fault.
"""
from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from sim_bridge.faults import FaultSpec
from sim_bridge.physics import ArmState, ReacherPhysics
from winflow_ros.env import task


def as_fault_spec(fault: FaultSpec | str) -> FaultSpec:
    """A FaultSpec from a spec or a fault name (default settings), validated (FaultError if not valid)."""
    spec = fault if isinstance(fault, FaultSpec) else FaultSpec(name=fault)
    spec.validate()
    return spec


class ReacherFaultEnv(gymnasium.Env):
    """Reacher-v5 with runtime faults; info carries "distance" (|fingertip - target|, m) and "fault" (its name)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, fault: FaultSpec | str = "none", seed: int | None = None) -> None:
        """seed seeds the first reset() that is given none, so ReacherFaultEnv(seed=s).reset() equals
        gymnasium.make("Reacher-v5").reset(seed=s)."""
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(task.OBSERVATION_SIZE,), dtype=np.float64)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(ReacherPhysics.n_actuators,), dtype=np.float32)
        self._fault = as_fault_spec(fault)
        self._first_seed = seed
        self._physics = ReacherPhysics(seed=seed)
        self._physics.apply_fault(self._fault)
        self._elapsed_steps = 0

    @property
    def physics(self) -> ReacherPhysics:
        return self._physics

    @property
    def fault(self) -> FaultSpec:
        return self._fault

    def set_fault(self, fault: FaultSpec | str) -> None:
        """Switch the fault now, mid-episode if need be (a joint outside a new range is clamped into it)."""
        spec = as_fault_spec(fault)
        self._physics.apply_fault(spec)
        self._fault = spec

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """New episode; options={"fault": FaultSpec or name} switches the fault first, else it is kept."""
        if options and "fault" in options:
            self.set_fault(options["fault"])
        if seed is None:
            seed, self._first_seed = self._first_seed, None
        else:
            self._first_seed = None
        super().reset(seed=seed)
        state = self._physics.reset(seed=seed)
        self._elapsed_steps = 0
        distance = task.distance(state.fingertip, state.target)
        return self._observation(state), {"distance": distance, "fault": self._fault.name}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One control step; the reward is Reacher-v5's, from the state after the step.

        The control cost is that of the applied (clamped) action; for actions inside action_space,
        which is what gymnasium's env receives too, it is the same number.
        """
        state = self._physics.step(action)
        applied = np.clip(action, self.action_space.low, self.action_space.high)
        reward, distance = task.reward(state.fingertip, state.target, applied)
        self._elapsed_steps += 1
        info = {"distance": distance, "fault": self._fault.name}
        return self._observation(state), reward, False, self._elapsed_steps >= task.EPISODE_STEPS, info

    @staticmethod
    def _observation(state: ArmState) -> np.ndarray:
        return task.observation(state.qpos, state.qvel, state.target, state.fingertip)


def make_env(fault: FaultSpec | str = "none", seed: int | None = None) -> ReacherFaultEnv:
    """A ReacherFaultEnv whose first reset and action_space are seeded with seed (when given)."""
    env = ReacherFaultEnv(fault=fault, seed=seed)
    if seed is not None:
        env.action_space.seed(seed)
    return env
