"""Measures the physics core: soft joint-limit overshoot under the faults, and steps per second.

Run from the repository root:  .venv/bin/python bench/sim_physics.py [--episodes 1000] [--seeds 5]
The overshoot figures are what docs/sim.md states and test/test_faults.py bounds; speeds are
given beside gymnasium's own Reacher-v5 measured in the same process.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.faults import FaultSpec  # noqa: E402
from winflow_ros.env.gym_env import ReacherFaultEnv  # noqa: E402
from sim_bridge.physics import ReacherPhysics  # noqa: E402


def worst_excursion(spec: FaultSpec, lo: float, hi: float, episodes: int, seed: int) -> float:
    """Largest excursion of joint1 beyond [lo, hi] under random bang-bang full torque, 50-step episodes."""
    physics, rng, worst = ReacherPhysics(seed=seed), np.random.default_rng(seed), 0.0
    physics.apply_fault(spec)
    for _ in range(episodes):
        physics.reset()
        for _ in range(50):
            q1 = physics.step(rng.choice([-1.0, 1.0], 2)).qpos[1]
            worst = max(worst, q1 - hi, lo - q1)
    return worst


def settled_penetration() -> float:
    """joint1 beyond 1.5 after 200 steps of constant full torque into the default reduced range."""
    physics = ReacherPhysics(seed=0)
    physics.apply_fault(FaultSpec("reduced_rom"))
    for _ in range(200):
        state = physics.step((0.0, 1.0))
    return float(state.qpos[1] - 1.5)


def steps_per_second(step, reset, steps: int) -> float:
    action = np.array([0.3, -0.3], np.float32)
    reset()
    start = time.perf_counter()
    for index in range(1, steps + 1):
        step(action)
        if index % 50 == 0:
            reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000, help="50-step episodes per seed and case")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--speed-steps", type=int, default=20000)
    args = parser.parse_args()

    cases = [
        ("reduced_rom [-1.5, 1.5]", FaultSpec("reduced_rom"), (-1.5, 1.5)),
        ("reduced_rom [-0.5, 0.5]", FaultSpec("reduced_rom", joint_range=(-0.5, 0.5)), (-0.5, 0.5)),
        ("actuator_damage+reduced_rom [-1.5, 1.5]", FaultSpec("actuator_damage+reduced_rom"), (-1.5, 1.5)),
        ("none (joint1's own limit [-3, 3])", FaultSpec("none"), (-3.0, 3.0)),
    ]
    steps = args.episodes * 50 * args.seeds
    print(f"joint1 overshoot beyond its range, worst over {steps} bang-bang full-torque steps:")
    for label, spec, (lo, hi) in cases:
        worst = max(worst_excursion(spec, lo, hi, args.episodes, seed) for seed in range(1, args.seeds + 1))
        print(f"  {label:42s} {worst:.4f} rad")
    print(f"settled penetration under constant full torque: {settled_penetration():.4f} rad")

    physics = ReacherPhysics(seed=0)
    ours = ReacherFaultEnv(seed=0)
    reference = gymnasium.make("Reacher-v5")
    reference.reset(seed=0)
    core = steps_per_second(physics.step, physics.reset, args.speed_steps)
    env = steps_per_second(ours.step, ours.reset, args.speed_steps)
    gym = steps_per_second(reference.step, reference.reset, args.speed_steps)
    print(f"ReacherPhysics.step      {core:8.0f} steps/s")
    print(f"ReacherFaultEnv.step     {env:8.0f} steps/s  ({env / gym:.2f} x gymnasium Reacher-v5)")
    print(f"gymnasium Reacher-v5     {gym:8.0f} steps/s")


if __name__ == "__main__":
    main()
