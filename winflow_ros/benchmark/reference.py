"""The level a fresh learner reaches on each broken arm: what recovery after a fault is measured against.

A damaged arm can never reach its intact level again, so recovery is measured against what SB3 SAC
(default hyperparameters) reaches when it learns that broken arm from scratch (docs/benchmarks.md,
"Reference levels on the broken arm", has the command and every seed). None where it is not measured.
"""
from __future__ import annotations

# Mean over seeds 0 and 1 of fresh SAC's final return (mean of its last 3 evaluations on the benchmark's
# 10 evaluation episodes) after FRESH_STEPS env steps under the fault: bench/bench_adaptation.py --sac
# (docs/results/adaptation/runs.json). Per seed: actuator damage -7.18, -7.15; reduced ROM -5.96, -5.18.
FRESH_STEPS = 10_000
FRESH_LEARNER_LEVELS: dict[str, float] = {"actuator_damage": -7.16, "reduced_rom": -5.57}


def fresh_learner_level(fault: str) -> float | None:
    """The reference level of a fault (a FAULTS name; combinations and 'none' have none)."""
    return FRESH_LEARNER_LEVELS.get(fault)
