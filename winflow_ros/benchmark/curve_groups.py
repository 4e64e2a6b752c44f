"""A sweep's completed runs grouped by (method, condition): the curves of every seed, the paper's labels (no ROS).

The report's tables (winflow_ros.benchmark.report) and figures (winflow_ros.benchmark.figures) read these.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from winflow_ros.analysis import metrics
from winflow_ros.benchmark.results import ResultStore, StoredRun, phase_records

METHOD_LABELS = {
    "sac": "SAC", "sac_reaction": "SAC + the flows' reaction", "ppo": "PPO", "ddpg": "DDPG", "cflownets": "CFlowNets",
    "winflownets_v1": "WINFlowNets-v1", "winflownets_v2": "WINFlowNets-v2", "winflownets": "WINFlowNets",
}
METHOD_ORDER = tuple(METHOD_LABELS)  # the paper's row order, WINFlowNets last
CONDITION_LABELS = {"normal": "Normal", "actuator_damage": "AD", "reduced_rom": "Reduced ROM"}
FAULT_CONDITIONS = ("actuator_damage", "reduced_rom")
ABLATION_METHODS = ("cflownets", "winflownets_v1", "winflownets_v2", "winflownets")


@dataclass(frozen=True)
class CurveGroup:
    """The measured-phase curves of every seed of one (method, condition)."""

    method: str
    condition: str
    steps: np.ndarray        # phase steps of the evaluation points
    means: np.ndarray        # (seeds, points) eval mean return
    ci_widths: np.ndarray    # (seeds, points) 2 std / sqrt(n) of each point
    wall_times: np.ndarray   # (seeds, points) wall seconds of each point since the phase's first evaluation
    seeds: tuple[int, ...]
    summaries: tuple[dict[str, Any], ...]
    run_steps: np.ndarray      # run env steps of every evaluation, both phases (the switch's step twice)
    run_means: np.ndarray      # (seeds, run points)
    run_ci_widths: np.ndarray  # (seeds, run points)

    @property
    def band(self) -> metrics.SeedBand:
        return metrics.seed_band(self.means)

    @property
    def run_band(self) -> metrics.SeedBand:
        return metrics.seed_band(self.run_means)

    @property
    def switch_step(self) -> int | None:
        """The run env step of the fault switch (None for the normal condition)."""
        spec = self.summaries[0]["spec"]
        return None if self.condition == "normal" else int(spec["normal_steps"])

    @property
    def warmup_steps(self) -> int:
        """Env steps before the method learns from its own actions: WINFlowNets' uniform warm-up,
        CFlowNets' pretraining transitions, SB3's learning_starts (0 where the method has none)."""
        config = self.summaries[0].get("method_config") or {}
        if self.method == "cflownets":
            return int(config.get("pretrain_steps") or 0)
        if self.method in ("winflownets", "winflownets_v2"):
            return int(config.get("warmup_steps") or 0)
        return int(config.get("learning_starts") or 0)

    def detection_steps(self) -> list[tuple[int, str]]:
        """(run env step, kind) of every seed's fault-monitor detections (empty for methods without one)."""
        return [(int(record["env_step"]), str(record.get("kind", "change")))
                for summary in self.summaries for record in (summary.get("detections") or [])]

    def table_metrics(self, settings: metrics.SampleEfficiencySettings) -> dict[str, Any]:
        return metrics.curve_metrics(self.steps, self.band.mean, settings)

    def seed_metrics(self, settings: metrics.SampleEfficiencySettings) -> list[dict[str, Any]]:
        return [metrics.curve_metrics(self.steps, curve, settings) for curve in self.means]


def load_groups(store: ResultStore, log: Callable[[str], None]) -> dict[tuple[str, str], CurveGroup]:
    """Completed runs grouped by (method, condition); unreadable or off-grid runs are left out (logged)."""
    runs: dict[tuple[str, str], list[StoredRun]] = {}
    for run_id in store.completed_run_ids():
        try:
            run = store.read_run(run_id)
        except ValueError as error:
            log(f"[report] leaving out {run_id}: {error}")
            continue
        runs.setdefault((run.summary["method"], run.summary["condition"]), []).append(run)
    groups = {}
    for key, members in runs.items():
        members.sort(key=lambda run: run.summary["seed"])
        reference = _grid_key(members[0].summary["spec"])
        kept = []
        for run in members:
            if _grid_key(run.summary["spec"]) != reference:
                log(f"[report] leaving out {run.summary['run_id']}: its budgets differ from seed {members[0].summary['seed']}'s")
                continue
            kept.append(run)
        curves = [_measured(run) for run in kept]
        whole = [([r["step"] for r in run.records], [r["eval_mean"] for r in run.records],
                  [r["ci_width"] for r in run.records]) for run in kept]
        groups[key] = CurveGroup(
            method=key[0],
            condition=key[1],
            steps=np.asarray(curves[0][0], dtype=np.int64),
            means=np.asarray([curve[1] for curve in curves]),
            ci_widths=np.asarray([curve[2] for curve in curves]),
            wall_times=np.asarray([curve[3] for curve in curves]),
            seeds=tuple(run.summary["seed"] for run in kept),
            summaries=tuple(run.summary for run in kept),
            run_steps=np.asarray(whole[0][0], dtype=np.int64),
            run_means=np.asarray([curve[1] for curve in whole]),
            run_ci_widths=np.asarray([curve[2] for curve in whole]),
        )
    return groups


def _grid_key(spec: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(spec[name] for name in ("normal_steps", "fault_steps", "eval_every", "eval_episodes", "eval_seed"))


def _measured(run: StoredRun) -> tuple[list[int], list[float], list[float], list[float]]:
    """(phase steps, evaluation means, CI widths, wall seconds since the phase began) of the measured phase."""
    chosen = phase_records(run.records, run.summary["measured_phase"])
    return ([record["phase_step"] for record in chosen], [record["eval_mean"] for record in chosen],
            [record["ci_width"] for record in chosen], [record["wall_time_s"] - chosen[0]["wall_time_s"] for record in chosen])
