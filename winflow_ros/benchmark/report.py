"""Tables and plots of a sweep's completed runs, in the layout of the paper's Tables 1-2 and figures.

Reads runs/*.json + runs/*.csv (results.ResultStore), recomputes every metric from the CSVs with the
given sample-efficiency settings, and writes report/report.md with:
- Table 1 (normal condition): Model | Final Performance | Sample Efficiency,
- Table 2 (fault conditions): AD and Reduced ROM, Final Perf. / Sample Eff. each,
- a per-run details table,
and report/curves_<condition>.png (mean over seeds, the bootstrap interval of the seed mean shaded, the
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

import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - the backend must be chosen first
import numpy as np  # noqa: E402

from winflow_ros.env.gym_env import make_env  # noqa: E402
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
            seeds=tuple(run.summary["seed"] for run in kept),
            summaries=tuple(run.summary for run in kept),
            run_steps=np.asarray(whole[0][0], dtype=np.int64),
            run_means=np.asarray([curve[1] for curve in whole]),
            run_ci_widths=np.asarray([curve[2] for curve in whole]),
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


def _band_limits(band: metrics.SeedBand, ci_widths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The shaded band: the seeds' bootstrap interval, or one seed's own evaluation CI (2 std / sqrt(n))."""
    if band.lower is not None:
        return band.lower, band.upper
    half = ci_widths[0] / 2.0
    return band.mean - half, band.mean + half


def _plot_group(axes: plt.Axes, steps: np.ndarray, band: metrics.SeedBand, ci_widths: np.ndarray, label: str,
                color: str) -> None:
    axes.plot(steps, band.mean, color=color, lw=1.6, label=f"{label} (n={band.n_seeds})")
    lower, upper = _band_limits(band, ci_widths)
    axes.fill_between(steps, lower, upper, color=color, alpha=0.2, lw=0)


def _save_figure(figure: plt.Figure, path: Path) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120)
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())


def fitted_range(groups: list[CurveGroup], fit_from: int, zero_torque: float) -> tuple[float, float]:
    """The main panel's y-range: every band after env step fit_from and the zero-torque level, with a margin."""
    lows, highs = [zero_torque], [zero_torque]
    for group in groups:
        lower, upper = _band_limits(group.run_band, group.run_ci_widths)
        late = group.run_steps > fit_from
        if not late.any():
            late = group.run_steps == group.run_steps.max()
        lows.append(float(lower[late].min()))
        highs.append(float(upper[late].max()))
    low, high = min(lows), max(highs)
    margin = max(0.5, 0.08 * (high - low))
    return low - margin, min(high + margin, 0.0) if high <= 0 else high + margin


def fit_start(groups: list[CurveGroup]) -> int:
    """Env step after which the y-range is fitted: the longest warm-up of the methods shown, and at least
    the first tenth of the normal phase (where a method without warm-up is still far from its level)."""
    normal_steps = int(groups[0].summaries[0]["spec"]["normal_steps"])
    return max([group.warmup_steps for group in groups] + [normal_steps // 10])


def plot_curves(groups: dict[tuple[str, str], CurveGroup], condition: str, methods: list[str], title: str, path: Path,
                references: dict[str, float]) -> None:
    """Right, the main panel: the curves over the run's env steps (a fault condition: the normal phase, the
    switch, the fault phase), the y-range fitted to them after the warm-up (values below clipped, marked
    at the bottom edge), the fault switch and each seed's fault-monitor detections marked. Left: the
    whole range, warm-up included."""
    chosen = [groups[method, condition] for method in methods]
    colors = {method: f"C{METHOD_ORDER.index(method)}" for method in methods}
    figure, (whole, main) = plt.subplots(1, 2, figsize=(11, 5), gridspec_kw={"width_ratios": [1, 3]})
    for method, group in zip(methods, chosen, strict=True):
        for axes in (whole, main):
            _plot_group(axes, group.run_steps, group.run_band, group.run_ci_widths, METHOD_LABELS[method], colors[method])
    styles = {"zero torque": ("#333333", "-."), "uniform random": ("#999999", ":")}
    for axes in (whole, main):
        for label, level in references.items():
            color, style = styles[label]
            axes.axhline(level, color=color, ls=style, lw=1.0, label=f"{label} ({level:.1f})")
        axes.grid(alpha=0.3)
        axes.set_xlabel("env steps")
    start = fit_start(chosen)
    low, high = fitted_range(chosen, start, references["zero torque"])
    main.set_ylim(low, high)
    clipped = False
    for method, group in zip(methods, chosen, strict=True):
        below = group.run_band.mean < low
        if below.any():
            clipped = True
            main.plot(group.run_steps[below], np.full(int(below.sum()), low), "v", color=colors[method], ms=6,
                      clip_on=False, zorder=5)
    switch = chosen[0].switch_step
    if switch is not None:
        fault = CONDITION_FAULTS[condition]
        for axes in (whole, main):
            axes.axvline(switch, color="#c0392b", lw=1.5, ls="--")
        main.annotate(f"fault switch: {fault}", (switch, 1.0), xycoords=("data", "axes fraction"), xytext=(-3, -4),
                      textcoords="offset points", rotation=90, va="top", ha="right", fontsize=8, color="#c0392b")
    marked: set[str] = set()
    for method, group in zip(methods, chosen, strict=True):
        for step, kind in group.detection_steps():
            marker = "v" if kind == "change" else "^"
            label = f"{METHOD_LABELS[method]}: {'change' if kind == 'change' else 'repair'} detected (a seed)"
            main.plot([step], [0.93], marker, color=colors[method], ms=7, mec="black", mew=0.5,
                      transform=main.get_xaxis_transform(), clip_on=False, zorder=6,
                      label=None if label in marked else label)
            marked.add(label)
    warmup = max(group.warmup_steps for group in chosen)
    notes = [f"y-range fitted after env step {start:,} ("
             + ("warm-up)" if start == warmup else "first tenth of the normal phase)")]
    if clipped:
        notes.append("▼: lower values, clipped (left: all)")
    main.set_xlabel("env steps\n" + "; ".join(notes), fontsize=9)
    episodes = chosen[0].summaries[0]["spec"]["eval_episodes"]
    whole.set_ylabel(f"average return ({episodes} deterministic episodes)")
    whole.set_title("whole range (warm-up included)", fontsize=9)
    main.set_title(title, fontsize=9)
    main.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.17), ncol=3)  # below: the curves stay clear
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
