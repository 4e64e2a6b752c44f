"""Whether the coverage test of `adapt_stale_inflow: familiar` tells old states the reduced range excludes from the rest.

Run from the repository root:
  .venv/bin/python bench/bench_coverage.py AGENT_CKPT... [--covering 2048]

Each saved WINFlowNets agent trained on the intact arm (a bench_adaptation normal phase, or a benchmark
checkpoint) holds its replay buffer. Its child states with the narrowed joint inside the reduced
range stand for the data a G fitted to the arm since a reduced-ROM switch would have (--covering of
them, evenly spaced: flow_update.COVERING_STATES); every stored child state is then tested against
them as F's stale steps are (neighbours.StoredInputs.covers: within FAMILIAR_RATIO spacings of the
nearest), and the share covered is printed by the narrowed joint's |angle|. Under actuator damage the
states stay the same, so the share inside the range is what such a test keeps there.
docs/learning.md ("Which edges the stale steps keep") has the figures.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_fault_signal import REDUCED_RANGE, narrowed_angle  # noqa: E402
from winflow_ros.flownets import WINFlowNetsAgent  # noqa: E402
from winflow_ros.flownets.neighbours import StoredInputs  # noqa: E402
from winflow_ros.flownets.buffer import evenly_spaced  # noqa: E402
from winflow_ros.flownets.flow_update import COVERING_STATES  # noqa: E402

ANGLE_BINS = (0.0, 1.0, 1.4, 1.5, 1.6, 1.8, 2.2, 3.2)  # rad of |angle|; the reduced range ends at 1.5


def coverage_by_angle(next_obs: np.ndarray, covering: int) -> tuple[float, list[tuple[float, float, int, float]]]:
    """(the share of child states beyond the reduced range; per |angle| bin (low, high, count, share covered)
    by the states inside the range)."""
    angle = np.abs(narrowed_angle(next_obs))
    inside = angle < REDUCED_RANGE.joint_range[1]
    reference = next_obs[inside][evenly_spaced(int(inside.sum()), covering)]
    stored = StoredInputs(reference)
    rows = []
    for low, high in zip(ANGLE_BINS, ANGLE_BINS[1:]):
        chosen = (angle >= low) & (angle < high)
        rows.append((low, high, int(chosen.sum()), float(stored.covers(next_obs[chosen]).mean()) if chosen.any() else float("nan")))
    return 1.0 - float(inside.mean()), rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agents", nargs="+", help="saved WINFlowNets agents (with their replay buffer)")
    parser.add_argument("--covering", type=int, default=COVERING_STATES, help="covering states inside the range")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for path in args.agents:
        buffer = WINFlowNetsAgent.load(path).flow_buffer
        next_obs = buffer.spread_transitions(0, buffer.size)[2]
        beyond, rows = coverage_by_angle(next_obs, args.covering)
        print(f"{path}: {buffer.size} child states, {beyond:.0%} beyond the reduced range")
        for low, high, count, share in rows:
            print(f"  |angle| in [{low:.1f}, {high:.1f}) rad: {count:6d} states, covered {share:.2f}")


if __name__ == "__main__":
    main()
