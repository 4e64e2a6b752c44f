"""TensorBoard scalars of a run (torch.utils.tensorboard, no ROS), for the RL user's habit: one set of tags
for the policy node's online runs (RunTelemetry) and the benchmark's offline runs (RunBoard).

The x-axis is the agent's env steps throughout, so the curves line up with the reports'. Tags:

- `episode/return`: each training episode's return (the learner's own actions: sampled for WINFlowNets,
  SAC's stochastic policy, DDPG's noisy one); online also `episode/buffer_size`
- `evaluation/return`: online each greedy evaluation episode, with `evaluation/round_mean` (a round's
  mean, at its end); benchmark each evaluation's mean over its episodes, with `evaluation/return_std`
- `loss/<name>`, `learning_rate/<name>`, `train/<name>` (scalar_group): what the learner reports after
  its updates (WINFlowNets: flow_loss, retrieval_loss, retrieval_lr; SB3: its `train/` logger values)
- `phase/index` (online: pretrain 0, warmup 1, dual 2) and a text entry per phase change
- `fault/active` (1 while a fault is switched on, 0 when repaired) and a text entry naming the fault
- `detection/event` (+1 a change detected, -1 a repair detected) and a text entry per detection

    tensorboard --logdir runs/<run>/tensorboard       (the main job's)
    tensorboard --logdir DIR/tensorboard              (`benchmark --tensorboard`)

The benchmark writes one log directory per run (DIR/tensorboard/<method>__<condition>__s<seed>), so
TensorBoard lists the runs by method, condition and seed; fault runs: the normal phase, then the fault
phase from the switch. A benchmark run flushes its log at each evaluation; one resumed from its
checkpoint at step T purges what an earlier session wrote after T (purge_step), so the curves hold each
step once.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from winflow_common.graph import AdaptationRecord, EpisodeRecord, FaultEventRecord

PHASE_INDEX = {"pretrain": 0, "warmup": 1, "dual": 2}


def scalar_group(name: str) -> str:
    """The tag group of a learner value: loss, learning_rate or train (entropy coefficient, KL, ...)."""
    if "loss" in name:
        return "loss"
    if name.endswith("_lr") or name == "learning_rate":
        return "learning_rate"
    return "train"


class ScalarBoard:
    """One TensorBoard log directory (created if missing) and the tags both kinds of run write."""

    def __init__(self, log_dir: Path, flush_secs: int, purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter  # only a run with TensorBoard needs it

        self.log_dir = Path(log_dir)
        self._writer = SummaryWriter(str(self.log_dir), purge_step=purge_step, flush_secs=flush_secs)

    @staticmethod
    def has_events(log_dir: Path) -> bool:
        return Path(log_dir).is_dir() and any(Path(log_dir).glob("events.out.tfevents.*"))

    def learner_values(self, env_step: int, values: Mapping[str, float | None]) -> None:
        """The learner's finite values under their scalar_group; None, NaN and inf are left out."""
        for name, value in values.items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self._writer.add_scalar(f"{scalar_group(name)}/{name}", value, env_step)

    def fault_switch(self, env_step: int, fault: str, text: str) -> None:
        self._writer.add_scalar("fault/active", 0 if fault == "none" else 1, env_step)
        self._writer.add_text("fault", text, env_step)

    def detection_event(self, env_step: int, kind: str, text: str) -> None:
        self._writer.add_scalar("detection/event", 1 if kind == "change" else -1, env_step)
        self._writer.add_text("detection", text, env_step)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class RunTelemetry(ScalarBoard):
    """The policy node's scalars: it hands every record it publishes (episodes, phase changes, its
    detections) and every fault event it hears to one of these."""

    def __init__(self, log_dir: Path) -> None:
        super().__init__(log_dir, flush_secs=10)  # a killed node loses 10 s at most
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
        self.learner_values(step, record.losses)

    def _end_round(self) -> None:
        if self._round and self._round_key is not None:
            self._writer.add_scalar("evaluation/round_mean", sum(self._round) / len(self._round), self._round_key[0])
        self._round, self._round_key = [], None

    def phase(self, phase: str) -> None:
        self._writer.add_scalar("phase/index", PHASE_INDEX.get(phase, -1), self.env_steps)
        self._writer.add_text("phase", f"{phase} from env step {self.env_steps}", self.env_steps)

    def fault_event(self, event: FaultEventRecord) -> None:
        settings = ", ".join(f"{k}={v}" for k, v in event.settings.items())
        self.fault_switch(self.env_steps, event.fault,
                          f"{event.fault} ({settings or 'no settings'}) at env step {self.env_steps}")

    def adaptation(self, record: AdaptationRecord) -> None:
        self.detection_event(record.env_step, record.kind,
                             f"{record.kind} detected at env step {record.env_step} (began near "
                             f"{record.change_step}; signal {record.signal:.4g}, baseline {record.baseline:.4g})")

    def close(self) -> None:
        self._end_round()
        super().close()


class RunBoard(ScalarBoard):
    """The scalars of one benchmark run (`benchmark --tensorboard`), written live by the run's worker."""

    def __init__(self, log_dir: Path, purge_step: int | None = None) -> None:
        super().__init__(log_dir, flush_secs=30, purge_step=purge_step)

    def evaluation(self, record: Mapping[str, Any]) -> None:
        step = record["step"]
        self._writer.add_scalar("evaluation/return", record["eval_mean"], step)
        self._writer.add_scalar("evaluation/return_std", record["eval_std"], step)

    def episode(self, env_step: int, episode_return: float, values: Mapping[str, float | None]) -> None:
        self._writer.add_scalar("episode/return", episode_return, env_step)
        self.learner_values(env_step, values)

    def fault(self, env_step: int, fault: str) -> None:
        self.fault_switch(env_step, fault, f"{fault} from env step {env_step}")

    def detection(self, record: Mapping[str, Any]) -> None:
        step = int(record["env_step"])
        kind = record.get("kind", "change")
        self.detection_event(step, kind, f"{kind} detected at env step {step}")

    def note(self, text: str, env_step: int) -> None:
        self._writer.add_text("run", text, env_step)
