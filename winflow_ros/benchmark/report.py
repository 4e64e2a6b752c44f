"""Tables and plots of a sweep's completed runs, in the layout of the paper's Tables 1-2 and figures.

Reads runs/*.json + runs/*.csv (results.ResultStore, grouped by curve_groups.load_groups), recomputes
every metric from the CSVs with the given sample-efficiency settings (analysis.metrics), and writes
report/report.md with:
- Table 1 (normal condition): Model | Final Performance | Sample Efficiency,
- Table 2 (fault conditions): AD and Reduced ROM, Final Perf. / Sample Eff. each,
- every method against SAC paired by seed (per-seed finals, the mean difference with its bootstrap
  interval, the flows' sampled returns), and the env steps and wall time each needs to reach the
  level both it and SAC reach,
- a per-run details table,
and, drawn by benchmark.figures, report/curves_<condition>.png (mean over seeds, the bootstrap interval of the seed mean shaded, the
zero-torque and uniform-random levels of the same evaluation episodes as reference lines; a fault
condition's curve is the whole run, normal phase then fault phase, with the fault switch and the flow
methods' detections marked; the main panel's y-range fits the curves after the warm-up, whose lower
values are clipped and marked, and a narrow panel shows the whole range),
report/ablation_normal.png (CFlowNets vs the WINFlowNets variants) and
report/ci_width_winflownets.png (the paper's CI-width-over-time figure).

Table entries are computed on the seed-averaged curve: final performance is the mean and std of its
last 20 points after step 0 (fewer when the curve is shorter: the table says n), sample efficiency the metrics.sample_efficiency of that curve, in env steps (for
fault conditions: env steps since the fault switch).
"""
from __future__ import annotations

import difflib
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from winflow_ros.analysis import metrics
from winflow_ros.benchmark.curve_groups import (
    ABLATION_METHODS,
    CONDITION_LABELS,
    FAULT_CONDITIONS,
    METHOD_LABELS,
    METHOD_ORDER,
    CurveGroup,
    load_groups,
)
from winflow_ros.benchmark.figures import BAND_LABEL, plot_ci_width, plot_curves
from winflow_ros.benchmark.results import ResultStore, atomic_write_text
from winflow_ros.benchmark.spec import CONDITION_FAULTS
from winflow_ros.env.gym_env import make_env
from winflow_ros.flownets.trainer import UniformRandomPolicy, ZeroTorquePolicy, evaluate


class ReportError(RuntimeError):
    """No report can be made (the message says why)."""


def _ordered(methods: set[str]) -> list[str]:
    return [method for method in METHOD_ORDER if method in methods]


def _format_final(values: dict[str, Any], bold: bool) -> str:
    text = f"{values['final_mean']:.2f} ± {values['final_std']:.2f}"
    if values["final_evaluations"] < metrics.FINAL_EVALUATIONS:
        text += f" (last {values['final_evaluations']})"
    return f"**{text}**" if bold else text


def reference_levels(condition: str, eval_seed: int, eval_episodes: int, action_dim: int = 2) -> dict[str, float]:
    """Average return of zero torque and of uniform random actions on the evaluation episodes of a
    condition's measured phase (under its fault for a fault condition)."""
    policies = {"zero torque": ZeroTorquePolicy(action_dim), "uniform random": UniformRandomPolicy(action_dim)}
    fault = CONDITION_FAULTS[condition]
    return {label: evaluate(make_env(fault=fault, seed=eval_seed), policy, eval_episodes, eval_seed)[0]
            for label, policy in policies.items()}


def _format_efficiency(steps: int | None, bold: bool) -> str:
    text = "not stabilised" if steps is None else f"{steps:,}"
    return f"**{text}**" if bold and steps is not None else text


def _best(values: dict[str, dict[str, Any]]) -> tuple[str | None, str | None]:
    """(method with the highest final performance, method with the fewest sample-efficiency steps)."""
    if len(values) < 2:
        return None, None
    final = max(values, key=lambda method: values[method]["final_mean"])
    efficient = [method for method in values if values[method]["sample_efficiency_steps"] is not None]
    fastest = min(efficient, key=lambda method: values[method]["sample_efficiency_steps"]) if efficient else None
    return final, fastest


def table_normal(groups: dict[tuple[str, str], CurveGroup], settings: metrics.SampleEfficiencySettings) -> str | None:
    """The paper's Table 1 layout for the normal condition, or None without normal runs."""
    methods = _ordered({method for method, condition in groups if condition == "normal"})
    if not methods:
        return None
    values = {method: groups[method, "normal"].table_metrics(settings) for method in methods}
    best_final, best_efficiency = _best(values)
    lines = ["| Model | Final Performance | Sample Efficiency (env steps) |", "| --- | --- | --- |"]
    for method in methods:
        lines.append(
            f"| {METHOD_LABELS[method]} | {_format_final(values[method], method == best_final)}"
            f" | {_format_efficiency(values[method]['sample_efficiency_steps'], method == best_efficiency)} |"
        )
    return "\n".join(lines)


def table_faults(groups: dict[tuple[str, str], CurveGroup], settings: metrics.SampleEfficiencySettings) -> str | None:
    """The paper's Table 2 layout (AD, Reduced ROM), or None without fault runs."""
    methods = _ordered({method for method, condition in groups if condition in FAULT_CONDITIONS})
    if not methods:
        return None
    cells: dict[str, list[str]] = {method: [] for method in methods}
    for condition in FAULT_CONDITIONS:
        values = {
            method: groups[method, condition].table_metrics(settings) for method in methods if (method, condition) in groups
        }
        best_final, best_efficiency = _best(values)
        for method in methods:
            if method not in values:
                cells[method] += ["—", "—"]
                continue
            cells[method] += [
                _format_final(values[method], method == best_final),
                _format_efficiency(values[method]["sample_efficiency_steps"], method == best_efficiency),
            ]
    lines = [
        "| Model | AD: Final Perf. | AD: Sample Eff. (env steps) | Reduced ROM: Final Perf. | Reduced ROM: Sample Eff. (env steps) |",
        "| --- | --- | --- | --- | --- |",
    ]
    lines += [f"| {METHOD_LABELS[method]} | " + " | ".join(cells[method]) + " |" for method in methods]
    return "\n".join(lines)


PAIRED_REFERENCE = "sac"  # the method every other is paired with by seed
LEVEL_WINDOW = 5  # evaluations per window mean: a level is reached when every later window mean is at or above it


def _seed_finals(group: CurveGroup, settings: metrics.SampleEfficiencySettings) -> dict[int, float]:
    return {seed: values["final_mean"] for seed, values in zip(group.seeds, group.seed_metrics(settings))}


def _per_seed(values: dict[int, float | None], seeds: list[int]) -> str:
    return ", ".join("—" if values.get(seed) is None else f"{values[seed]:.2f}" for seed in seeds)


def _compared(groups: dict[tuple[str, str], CurveGroup]) -> list[tuple[str, CurveGroup, CurveGroup]]:
    """(condition label, method's group, SAC's group) for every method run beside SAC on a condition."""
    pairs = []
    for condition, label in CONDITION_LABELS.items():
        if (PAIRED_REFERENCE, condition) in groups:
            methods = _ordered({method for method, cond in groups if cond == condition} - {PAIRED_REFERENCE})
            pairs += [(label, groups[method, condition], groups[PAIRED_REFERENCE, condition]) for method in methods]
    return pairs


def table_paired(groups: dict[tuple[str, str], CurveGroup], settings: metrics.SampleEfficiencySettings) -> str | None:
    """Each method against SAC on the seeds both ran: every seed's final performance, the mean difference
    with its 95 % bootstrap interval over the seeds (a seed's runs share the env and evaluation episodes,
    so pairing removes what they have in common), and the flows' sampled return beside their greedy one."""
    lines = ["| Condition | Model | Seeds | Final per seed | SAC per seed | Minus SAC, mean (95 % bootstrap interval) "
             "| Sampled return per seed |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for label, group, reference in _compared(groups):
        finals, sac = _seed_finals(group, settings), _seed_finals(reference, settings)
        difference = metrics.paired_difference(finals, sac)
        if difference is None:
            continue
        seeds = list(difference.seeds)
        sampled = {summary["seed"]: (summary.get("counters") or {}).get("sampled_return") for summary in group.summaries}
        lines.append(f"| {label} | {METHOD_LABELS[group.method]} | {', '.join(map(str, seeds))} | "
                     f"{_per_seed(finals, seeds)} | {_per_seed(sac, seeds)} | {difference} | {_per_seed(sampled, seeds)} |")
    return "\n".join(lines) if len(lines) > 2 else None


def _time_to(group: CurveGroup, level: float) -> str:
    """When the seed-mean curve reaches `level` and stays: its env step and the seeds' mean wall time there."""
    index = metrics.level_reached_at(group.band.mean, level, LEVEL_WINDOW)
    if index is None:
        return "not reached"
    return f"{int(group.steps[index]):,} steps, {group.wall_times[:, index].mean() / 60:.1f} min"


def table_time_to_level(groups: dict[tuple[str, str], CurveGroup],
                        settings: metrics.SampleEfficiencySettings) -> str | None:
    """Env steps and wall time until each method and SAC reach the same level and stay there. The level
    is SAC's final performance, or where either seed-mean curve's last window mean ends below it, the
    lower of those: the best level both reach."""
    lines = ["| Condition | Model | Level | Model reaches it after | SAC reaches it after |", "| --- | --- | --- | --- | --- |"]
    for label, group, reference in _compared(groups):
        if group.steps.shape != reference.steps.shape or min(group.steps.size, reference.steps.size) < LEVEL_WINDOW:
            continue
        ends = [float(metrics.moving_average(g.band.mean, LEVEL_WINDOW)[-1]) for g in (group, reference)]
        level = min(reference.table_metrics(settings)["final_mean"], *ends)
        lines.append(f"| {label} | {METHOD_LABELS[group.method]} | {level:.2f} | {_time_to(group, level)} "
                     f"| {_time_to(reference, level)} |")
    return "\n".join(lines) if len(lines) > 2 else None


def table_details(groups: dict[tuple[str, str], CurveGroup], settings: metrics.SampleEfficiencySettings) -> str:
    """One row per (method, condition): seeds, per-seed metrics, speed."""
    lines = [
        "| Model | Condition | Seeds | Final perf. over seeds (mean ± std) | Sample eff. per seed (env steps) "
        "| Env steps/s (mean) | Wall time per run (mean) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for condition in CONDITION_LABELS:
        for method in _ordered({method for method, cond in groups if cond == condition}):
            group = groups[method, condition]
            per_seed = group.seed_metrics(settings)
            finals = np.asarray([values["final_mean"] for values in per_seed])
            efficiency = ", ".join(
                "n/s" if values["sample_efficiency_steps"] is None else f"{values['sample_efficiency_steps']:,}"
                for values in per_seed
            )
            speed = np.mean([summary["timing"]["env_steps_per_s"] for summary in group.summaries])
            wall = np.mean([summary["timing"]["wall_s"] for summary in group.summaries])
            lines.append(
                f"| {METHOD_LABELS[method]} | {CONDITION_LABELS[condition]} | {', '.join(map(str, group.seeds))}"
                f" | {finals.mean():.2f} ± {finals.std():.2f} | {efficiency} | {speed:.0f} | {wall / 60:.1f} min |"
            )
    return "\n".join(lines)


def write_report(out_dir: str | Path, settings: metrics.SampleEfficiencySettings, log: Callable[[str], None]) -> Path:
    """Write report/report.md and its PNGs for the completed runs in out_dir; returns the markdown path."""
    store = ResultStore(out_dir)
    groups = load_groups(store, log)
    if not groups:
        raise ReportError(f"no completed runs in {store.runs_dir}")
    report_dir = store.report_dir
    report_dir.mkdir(parents=True, exist_ok=True)
    sections = [
        "# Benchmark report",
        # Named relative to the results folder, so the line stays true when the folder is copied (docs/results/).
        f"Runs: {sum(len(group.seeds) for group in groups.values())} completed runs in `runs/` of this results "
        f"folder (`{store.out_dir.name}/`).",
        "Final performance: mean ± std of the last 20 evaluations of the seed-averaged curve, never the one "
        "at step 0 before training ('(last n)' where fewer exist; each evaluation: average dense return of "
        "10 deterministic episodes on fixed seeds). "
        f"Sample efficiency (env steps; fault conditions: since the fault switch): first evaluation after which "
        f"every {settings.window}-evaluation window mean stays within max({settings.rel_tolerance:g}·|final|, "
        f"{settings.abs_tolerance:g}) of the final performance; 'not stabilised' if the last window is outside. "
        "Definitions: docs/experiments.md.",
    ]
    normal = table_normal(groups, settings)
    if normal:
        sections += ["## Table 1: normal environment", normal]
    faults = table_faults(groups, settings)
    if faults:
        sections += ["## Table 2: faulty environments", faults]
    paired = table_paired(groups, settings)
    if paired:
        sections += ["## Against SAC, paired by seed", "Final performance per seed: the mean of that seed's last 20 "
                     "evaluations. Sampled return: the mean dense return of the last 20 training episodes, whose "
                     "actions the flow methods sample (—: the method does not record it).", paired]
    timed = table_time_to_level(groups, settings)
    if timed:
        sections += ["## Time to a level", f"The first evaluation of the seed-mean curve from which every mean of "
                     f"{LEVEL_WINDOW} consecutive evaluations stays at or above the level, in env steps and in the "
                     "seeds' mean wall time since the phase's first evaluation (each run's own clock: it compares between "
                     "runs that shared the machine alike, as a sweep's runs started together do until the first "
                     "of them ends).", timed]
    sections += ["## Learning curves", "Mean over seeds of each evaluation, over the run's env steps (a fault "
                 "condition: the normal phase, the fault switch (red dashed line), the fault phase; its table entries "
                 "count from the switch). The right panel's y-range fits the curves after the warm-up; lower values are "
                 "clipped and marked ▼ on its bottom edge, and the left panel shows the whole range. Triangles at the "
                 "top: each seed's fault-monitor detections (flow methods)."]
    references = {}
    for condition, label in CONDITION_LABELS.items():
        methods = _ordered({method for method, cond in groups if cond == condition})
        if not methods:
            continue
        spec = groups[methods[0], condition].summaries[0]["spec"]
        references[condition] = reference_levels(condition, spec["eval_seed"], spec["eval_episodes"])
        name = f"curves_{condition}.png"
        plot_curves(groups, condition, methods, f"{label}: mean over seeds; shaded: {BAND_LABEL}",
                    report_dir / name, references[condition])
        sections.append(f"![{label}]({name})")
    ablation = [method for method in ABLATION_METHODS if (method, "normal") in groups]
    if len(ablation) >= 2:
        plot_curves(groups, "normal", ablation, f"Ablation (normal): CFlowNets and WINFlowNets variants; shaded: "
                    f"{BAND_LABEL}", report_dir / "ablation_normal.png", references["normal"])
        sections += ["## Ablation", "![ablation](ablation_normal.png)"]
    if any(method == "winflownets" for method, _ in groups):
        plot_ci_width(groups, report_dir / "ci_width_winflownets.png")
        sections += ["## WINFlowNets CI width over time", "![ci width](ci_width_winflownets.png)"]
    sections += ["## Per-run details", table_details(groups, settings)]
    path = report_dir / "report.md"
    atomic_write_text(path, "\n\n".join(sections) + "\n")
    log(f"[report] wrote {path}")
    return path


def check_report(out_dir: str | Path, settings: metrics.SampleEfficiencySettings, log: Callable[[str], None]) -> list[str]:
    """Redraw out_dir's report from its runs/ in a scratch copy and compare it with the committed report.md.

    Returns the unified diff (empty: the committed tables are what the runs give); out_dir is not changed.
    """
    store = ResultStore(out_dir)
    committed = store.report_dir / "report.md"
    if not committed.is_file():
        raise ReportError(f"no report to check: {committed} does not exist")
    if not store.runs_dir.is_dir():
        raise ReportError(f"{committed} cannot be redrawn: {store.runs_dir} does not exist")
    with tempfile.TemporaryDirectory() as scratch:
        copy = Path(scratch) / store.out_dir.name  # the same folder name: the Runs line names it
        shutil.copytree(store.runs_dir, copy / "runs")
        redrawn = write_report(copy, settings, log).read_text("utf-8")
    return list(difflib.unified_diff(committed.read_text("utf-8").splitlines(), redrawn.splitlines(),
                                     f"{committed} (committed)", "redrawn from runs/", lineterm=""))
