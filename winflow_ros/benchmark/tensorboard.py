"""TensorBoard scalars of one benchmark run (`benchmark --tensorboard`), written live by the run's worker.

One log directory per run (DIR/tensorboard/<method>__<condition>__s<seed>), so TensorBoard lists the
runs by method, condition and seed. The x-axis is the run's env steps (fault runs: the normal phase,
then the fault phase from the switch). The tags follow winflow_ros.control.telemetry (the main job's):

- `evaluation/return` and `evaluation/return_std`: each evaluation (mean and std over its episodes)
- `episode/return`: each training episode's return (the learner's own actions: sampled for WINFlowNets,
  SAC's stochastic policy, DDPG's noisy one)
- `loss/<name>`, `learning_rate/<name>`, `train/<name>`: what the learner reports after its updates
  (WINFlowNets: flow_loss, retrieval_loss, retrieval_lr; SB3: its `train/` logger values), at the
  episode's end
- `fault/active`: 0 from the start, 1 from the fault switch, with a text entry naming the fault
- `detection/event`: +1 a change detected, -1 a repair ("revert") detected, at its env step (flow methods)

The run flushes its log at each evaluation. A run resumed from its checkpoint at step T purges what an
earlier session wrote after T (purge_step), so the curves hold each step once.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def scalar_group(name: str) -> str:
    """The tag group of a learner value: loss, learning_rate or train (entropy coefficient, KL, ...)."""
    if "loss" in name:
        return "loss"
    if name.endswith("_lr") or name == "learning_rate":
        return "learning_rate"
    return "train"


class RunBoard:
    """The TensorBoard writer of one benchmark run."""

    def __init__(self, log_dir: Path, purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter  # only --tensorboard needs it

        self.log_dir = Path(log_dir)
        self._writer = SummaryWriter(str(self.log_dir), purge_step=purge_step, flush_secs=30)

    @staticmethod
    def has_events(log_dir: Path) -> bool:
        return Path(log_dir).is_dir() and any(Path(log_dir).glob("events.out.tfevents.*"))

    def evaluation(self, record: Mapping[str, Any]) -> None:
        step = record["step"]
        self._writer.add_scalar("evaluation/return", record["eval_mean"], step)
        self._writer.add_scalar("evaluation/return_std", record["eval_std"], step)

    def episode(self, env_step: int, episode_return: float, values: Mapping[str, float | None]) -> None:
        self._writer.add_scalar("episode/return", episode_return, env_step)
        for name, value in values.items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self._writer.add_scalar(f"{scalar_group(name)}/{name}", value, env_step)

    def fault(self, env_step: int, fault: str) -> None:
        self._writer.add_scalar("fault/active", 0 if fault == "none" else 1, env_step)
        self._writer.add_text("fault", f"{fault} from env step {env_step}", env_step)

    def detection(self, record: Mapping[str, Any]) -> None:
        step = int(record["env_step"])
        kind = record.get("kind", "change")
        self._writer.add_scalar("detection/event", 1 if kind == "change" else -1, step)
        self._writer.add_text("detection", f"{kind} detected at env step {step}", step)

    def note(self, text: str, env_step: int) -> None:
        self._writer.add_text("run", text, env_step)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()
