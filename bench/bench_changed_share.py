"""The changed share a detection would measure, on the intact arm and under each fault, from saved agents.

Run from the repository root:
  .venv/bin/python bench/bench_changed_share.py AGENT_CKPT... [--steps 1500]

Each saved WINFlowNets agent (e.g. bench_adaptation's cached normal phases, --cache/normal_s0_50000.ckpt)
keeps training for up to --steps env steps under each condition (none, actuator_damage, reduced_rom),
stopping at its first detection. Then neighbours.changed_ratios and changed_share are read with the
copy of G taken at that detection, over the transitions since its change point (on the intact arm,
with no detection: G as it is, over every transition since the start). Printed per agent and
condition: the detection, the per-transition ratios' 10/50/90 % quantiles (fresh and held-out older),
and the changed share at cuts 2, 4 (CHANGED_RATIO, what the monitor records) and 8.
docs/learning.md ("How much of the old data a change made wrong") has the figures.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from winflow_ros.env.gym_env import make_env  # noqa: E402
from winflow_ros.flownets import WINFlowNetsAgent  # noqa: E402
from winflow_ros.flownets.neighbours import CHANGED_RATIO, changed_ratios, changed_share  # noqa: E402
from winflow_ros.flownets.networks import matmul_precision  # noqa: E402
from winflow_ros.flownets.trainer import run_episode  # noqa: E402

CONDITIONS = ("none", "actuator_damage", "reduced_rom")
CUTS = (2.0, CHANGED_RATIO, 8.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agents", nargs="+")
    parser.add_argument("--steps", type=int, default=1500, help="most env steps under each condition")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for index, path in enumerate(args.agents):
        for condition in CONDITIONS:
            agent = WINFlowNetsAgent.load(path)
            switch = agent.env_steps
            env = make_env(fault=condition, seed=1000 + index)
            while agent.env_steps < switch + args.steps and agent.monitor.reference is None:
                run_episode(env, agent)
            detected = agent.monitor.reference is not None
            since = agent.detections[-1]["change_step"] if detected else switch
            with matmul_precision(agent.precision):
                fresh, older = changed_ratios(agent.monitor.reference if detected else agent.retrieval,
                                              agent.flow_buffer, agent.env_steps - max(since, switch))
            detection = f"detected after {agent.env_steps - switch}" if detected else "no detection"
            print(f"{Path(path).name} {condition:16s} {detection:20s} fresh q10/50/90 "
                  f"{np.round(np.quantile(fresh, [0.1, 0.5, 0.9]), 2)}, older {np.round(np.quantile(older, [0.1, 0.5, 0.9]), 2)}"
                  f" | changed share at {CUTS}: {[round(changed_share(fresh, older, cut), 2) for cut in CUTS]}",
                  flush=True)


if __name__ == "__main__":
    main()
