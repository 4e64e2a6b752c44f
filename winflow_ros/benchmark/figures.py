"""The report's figures: learning curves per condition (mean over seeds, the bootstrap band of the seed mean),
the ablation and WINFlowNets' CI width over time (matplotlib, no ROS).

A fault condition's curve is the whole run, normal phase then fault phase, with the fault switch and the
flow methods' detections marked; the main panel's y-range fits the curves after the warm-up, whose lower
values are clipped and marked, and a narrow panel shows the whole range.
"""
from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - the backend must be chosen first
import numpy as np  # noqa: E402

from winflow_ros.analysis import metrics  # noqa: E402
from winflow_ros.benchmark.curve_groups import CONDITION_LABELS, METHOD_LABELS, METHOD_ORDER, CurveGroup  # noqa: E402
from winflow_ros.benchmark.results import atomic_write_bytes  # noqa: E402
from winflow_ros.benchmark.spec import CONDITION_FAULTS  # noqa: E402

# With 3 seeds the percentile bootstrap of the mean is nearly the seeds' range and covers the true
# mean about 75 % of the time (simulated), so the label does not call it a 95 % interval.
BAND_LABEL = "bootstrap 2.5-97.5 % of the seed mean (1 seed: eval CI)"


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
