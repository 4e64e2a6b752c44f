"""TensorBoard scalars of an online run (torch.utils.tensorboard, no ROS), for the RL user's habit.

The policy node hands every record it publishes (episodes, phase changes, its detections) and every
fault event it hears to a RunTelemetry; the x-axis is the agent's env steps throughout, so the curves
line up with the report's. Tags:

- `episode/return` (training episodes, sampled actions), `episode/buffer_size`
- `evaluation/return` (each greedy evaluation episode), `evaluation/round_mean` (a round's mean, at its end)
- `loss/<name>` (flow_loss, retrieval_loss) and `learning_rate/<name>` (retrieval_lr)
- `phase/index` (pretrain 0, warmup 1, dual 2) and a text entry per phase change
- `fault/active` (1 while a fault is switched on, 0 when repaired) and a text entry with its settings
- `detection/event` (+1 a change detected, -1 a repair detected) and a text entry per detection

    tensorboard --logdir runs/<run>/tensorboard
"""
from __future__ import annotations

import math
from pathlib import Path

from winflow_common.graph import AdaptationRecord, EpisodeRecord, FaultEventRecord

PHASE_INDEX = {"pretrain": 0, "warmup": 1, "dual": 2}


class RunTelemetry:
    """Writes one run's scalars into a TensorBoard log directory (created if missing)."""

    def __init__(self, log_dir: Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = Path(log_dir)
        self._writer = SummaryWriter(str(self.log_dir), flush_secs=10)  # a killed node loses 10 s at most
        self.env_steps = 0  # the last record's: where events without a step of their own are put
        self._round: list[float] = []
        self._round_key: tuple[int, int] | None = None

    def episode(self, record: EpisodeRecord) -> None:
        self.env_steps = record.env_steps
        step = record.env_steps
        if record.evaluation:
            key = (record.env_steps, record.evaluation_round or 0)
            if key != self._round_key:
                self._end_round()
                self._round_key = key
            self._round.append(record.episode_return)
            self._writer.add_scalar("evaluation/return", record.episode_return, step)
            return
        self._end_round()
        if not record.training:
            return  # act-only: nothing learned, the counters are frozen
        self._writer.add_scalar("episode/return", record.episode_return, step)
        if record.buffer_size is not None:
            self._writer.add_scalar("episode/buffer_size", record.buffer_size, step)
        for name, value in record.losses.items():
            if value is not None and math.isfinite(value):
                group = "learning_rate" if name.endswith("_lr") else "loss"
                self._writer.add_scalar(f"{group}/{name}", value, step)

    def _end_round(self) -> None:
        if self._round and self._round_key is not None:
            self._writer.add_scalar("evaluation/round_mean", sum(self._round) / len(self._round), self._round_key[0])
        self._round, self._round_key = [], None

    def phase(self, phase: str) -> None:
        self._writer.add_scalar("phase/index", PHASE_INDEX.get(phase, -1), self.env_steps)
        self._writer.add_text("phase", f"{phase} from env step {self.env_steps}", self.env_steps)

    def fault_event(self, event: FaultEventRecord) -> None:
        self._writer.add_scalar("fault/active", 0 if event.fault == "none" else 1, self.env_steps)
        settings = ", ".join(f"{k}={v}" for k, v in event.settings.items())
        self._writer.add_text("fault", f"{event.fault} ({settings or 'no settings'}) at env step {self.env_steps}",
                              self.env_steps)

    def adaptation(self, record: AdaptationRecord) -> None:
        self._writer.add_scalar("detection/event", 1 if record.kind == "change" else -1, record.env_step)
        self._writer.add_text("detection", f"{record.kind} detected at env step {record.env_step} (began near "
                              f"{record.change_step}; G error {record.signal:.4g}, baseline {record.baseline:.4g})",
                              record.env_step)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._end_round()
        self._writer.close()
