"""Tables and plots of a sweep's completed runs, in the layout of the paper's Tables 1-2 and figures.

Reads runs/*.json + runs/*.csv (results.ResultStore), recomputes every metric from the CSVs with the
given sample-efficiency settings, and writes report/report.md with:
- Table 1 (normal condition): Model | Final Performance | Sample Efficiency,
- Table 2 (fault conditions): AD and Reduced ROM, Final Perf. / Sample Eff. each,
- a per-run details table,
and report/curves_<condition>.png (mean over seeds, 95% bootstrap interval over seeds shaded, the
zero-torque and uniform-random levels of the same evaluation episodes as reference lines),
report/ablation_normal.png (CFlowNets vs the WINFlowNets variants) and
report/ci_width_winflownets.png (the paper's CI-width-over-time figure).

Table entries are computed on the seed-averaged curve: final performance is the mean and std of its
last 20 points after step 0 (fewer when the curve is shorter: the table says n), sample efficiency the metrics.sample_efficiency of that curve, in env steps (for
fault conditions: env steps since the fault switch).
"""
from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - the backend must be chosen first
import numpy as np  # noqa: E402

from winflow_ros.gym_env import make_env  # noqa: E402
from winflow_ros.benchmark import metrics  # noqa: E402
from winflow_ros.benchmark.spec import CONDITION_FAULTS  # noqa: E402
from winflow_ros.flownets.trainer import UniformRandomPolicy, ZeroTorquePolicy, evaluate  # noqa: E402
from winflow_ros.benchmark.results import ResultStore, StoredRun, atomic_write_bytes, atomic_write_text, phase_curve  # noqa: E402

METHOD_LABELS = {
    "sac": "SAC", "ppo": "PPO", "ddpg": "DDPG", "cflownets": "CFlowNets",
    "winflownets_v1": "WINFlowNets-v1", "winflownets_v2": "WINFlowNets-v2", "winflownets": "WINFlowNets",
}
METHOD_ORDER = tuple(METHOD_LABELS)  # the paper's row order, WINFlowNets last
CONDITION_LABELS = {"normal": "Normal", "actuator_damage": "AD", "reduced_rom": "Reduced ROM"}
FAULT_CONDITIONS = ("actuator_damage", "reduced_rom")
ABLATION_METHODS = ("cflownets", "winflownets_v1", "winflownets_v2", "winflownets")
# With 3 seeds the percentile bootstrap of the mean is nearly the seeds' range and covers the true
# mean about 75 % of the time (simulated), so the label does not call it a 95 % interval.
BAND_LABEL = "bootstrap 2.5-97.5 % of the seed mean (1 seed: eval CI)"


class ReportError(RuntimeError):
    """No report can be made (the message says why)."""


@dataclass(frozen=True)
class CurveGroup:
    """The measured-phase curves of every seed of one (method, condition)."""

    method: str
    condition: str
    steps: np.ndarray        # phase steps of the evaluation points
    means: np.ndarray        # (seeds, points) eval mean return
    ci_widths: np.ndarray    # (seeds, points) 2 std / sqrt(n) of each point
    seeds: tuple[int, ...]
    summaries: tuple[dict[str, Any], ...]

    @property
    def band(self) -> metrics.SeedBand:
        return metrics.seed_band(self.means)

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
        groups[key] = CurveGroup(
            method=key[0],
            condition=key[1],
            steps=np.asarray(curves[0][0], dtype=np.int64),
            means=np.asarray([curve[1] for curve in curves]),
            ci_widths=np.asarray([curve[2] for curve in curves]),
            seeds=tuple(run.summary["seed"] for run in kept),
            summaries=tuple(run.summary for run in kept),
        )
    return groups


def _grid_key(spec: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(spec[name] for name in ("normal_steps", "fault_steps", "eval_every", "eval_episodes", "eval_seed"))


def _measured(run: StoredRun) -> tuple[list[int], list[float], list[float]]:
    phase = run.summary["measured_phase"]
    steps, means = phase_curve(run.records, phase)
    widths = [record["ci_width"] for record in run.records if record["phase"] == phase]
    return steps, means, widths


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


def _x_label(condition: str) -> str:
    return "env steps" if condition == "normal" else "env steps since the fault switch"


def _plot_group(axes: plt.Axes, group: CurveGroup, label: str) -> None:
    band = group.band
    line = axes.plot(group.steps, band.mean, label=f"{label} (n={band.n_seeds})")[0]
    if band.lower is not None:
        axes.fill_between(group.steps, band.lower, band.upper, color=line.get_color(), alpha=0.2)
    else:  # one seed: shade that run's own evaluation CI (2 std / sqrt(n))
        half = group.ci_widths[0] / 2.0
        axes.fill_between(group.steps, band.mean - half, band.mean + half, color=line.get_color(), alpha=0.2)


def _save_figure(figure: plt.Figure, path: Path) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120)
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())


def plot_curves(groups: dict[tuple[str, str], CurveGroup], condition: str, methods: list[str], title: str, path: Path,
                references: dict[str, float]) -> None:
    """Left: the whole curve (warm-up included); right, the main panel: the trained part, its y-range from
    the curves (their bands) after the first tenth of the budget and the zero-torque level, up to 0
    (the best return)."""
    figure, (whole, trained) = plt.subplots(1, 2, figsize=(10, 4.5), gridspec_kw={"width_ratios": [1, 2.6]})
    for method in methods:
        for axes in (whole, trained):
            _plot_group(axes, groups[method, condition], METHOD_LABELS[method])
    styles = {"zero torque": ("#333333", "-."), "uniform random": ("#999999", ":")}
    for axes in (whole, trained):
        for label, level in references.items():
            color, style = styles[label]
            axes.axhline(level, color=color, ls=style, lw=1.0, label=f"{label} ({level:.1f})")
        axes.grid(alpha=0.3)
        axes.set_xlabel(_x_label(condition))
    lows = [references["zero torque"]]
    for method in methods:
        group = groups[method, condition]
        late = group.steps >= 0.1 * group.steps.max()
        band = group.band
        lower = band.lower if band.lower is not None else band.mean - group.ci_widths[0] / 2.0
        lows.append(float(np.min(lower[late])))
    trained.set_ylim(min(lows) - 0.5, 0.0)
    episodes = groups[methods[0], condition].summaries[0]["spec"]["eval_episodes"]
    whole.set_ylabel(f"average return ({episodes} deterministic episodes)")
    whole.set_title("whole curve (warm-up included)", fontsize=9)
    trained.set_title(title, fontsize=9)
    trained.legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    _save_figure(figure, path)


def plot_ci_width(groups: dict[tuple[str, str], CurveGroup], path: Path) -> None:
    figure, axes = plt.subplots(figsize=(7, 4.5))
    for condition in CONDITION_LABELS:
        if ("winflownets", condition) in groups:
            group = groups["winflownets", condition]
            axes.plot(group.steps, group.ci_widths.mean(axis=0), label=f"{CONDITION_LABELS[condition]} (n={len(group.seeds)})")
    axes.set_xlabel("env steps of the measured phase (fault: since the switch)")
    axes.set_ylabel("CI width 2·std/√n of the average return")
    axes.set_title("WINFlowNets: evaluation CI width over time (mean over seeds)", fontsize=10)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    _save_figure(figure, path)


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
        f"Runs: {sum(len(group.seeds) for group in groups.values())} completed runs in `{store.runs_dir}`.",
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
    sections.append("## Learning curves")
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
