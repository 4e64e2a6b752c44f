"""The level a fresh learner reaches on each broken arm: what recovery after a fault is measured against.

A damaged arm can never reach its intact level again, so recovery is measured against what SB3 SAC
(default hyperparameters) reaches when it learns that broken arm from scratch (docs/benchmarks.md,
"Reference levels on the broken arm", has the command and every seed). None where it is not measured.
"""
from __future__ import annotations

# Mean over seeds of fresh SAC's final return (mean of its last 3 evaluations on the benchmark's 10
# evaluation episodes) after FRESH_STEPS env steps under the fault.
FRESH_STEPS = 15_000
FRESH_LEARNER_LEVELS: dict[str, float] = {}


def fresh_learner_level(fault: str) -> float | None:
    """The reference level of a fault (a FAULTS name; combinations and 'none' have none)."""
    return FRESH_LEARNER_LEVELS.get(fault)
