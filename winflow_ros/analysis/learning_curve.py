"""The learning curve PNG of a run: returns over env steps, phases, fault switches, detections (matplotlib, no ROS).

Training returns (sampled actions) with their moving average, evaluation rounds (or episodes) with
their spread, act-only episodes apart, policy restarts, the zero-torque levels, each fault segment's
recovery threshold, the policy's detections and each fault switch as a labelled line.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from winflow_ros.analysis import metrics
from winflow_ros.analysis.records import RunLog
from winflow_ros.analysis.summary import Summary
from winflow_ros.analysis.timeline import evaluation_rounds
from winflow_ros.env import task

PHASE_COLOURS = {"pretrain": "#d9d9d9", "warmup": "#fde0c5", "dual": "#d4e8d4"}


def plot(run: RunLog, summary: Summary, path: Path) -> None:
    """Training and evaluation returns over env steps, phases shaded, each fault switch a labelled line."""
    from matplotlib.figure import Figure

    steps = np.array([e.env_steps for e in run.training_episodes])
    returns = np.array([e.ret for e in run.training_episodes])
    figure = Figure(figsize=(10, 6), dpi=110)
    axes = figure.add_subplot()
    shaded = set()
    for phase, start, end in summary.phases:
        axes.axvspan(start, end, color=PHASE_COLOURS.get(phase, "#eeeeee"), alpha=0.8, lw=0,
                     label=None if phase in shaded else f"phase: {phase}")
        shaded.add(phase)
    axes.plot(steps, returns, ".", color="#7f7f7f", ms=3, alpha=0.6, label="training episode return (sampled)")
    window = summary.training_window
    if len(returns) >= window:
        axes.plot(steps[window - 1:], metrics.moving_average(returns, window), color="#1f4e9c", lw=1.8,
                  label=f"training moving average ({window} episodes)")
    evaluation, rounds = run.evaluation_episodes, evaluation_rounds(run.evaluation_episodes)
    if rounds:
        axes.errorbar([e.env_steps for e in rounds], [e.ret for e in rounds], yerr=[e.spread for e in rounds],
                      fmt="D-", color="#8e44ad", ms=4, lw=1.2, capsize=2,
                      label="evaluation round (argmax of F on fixed targets): mean ± std")
    elif evaluation:
        axes.plot([e.env_steps for e in evaluation], [e.ret for e in evaluation], "D-", color="#8e44ad", ms=4,
                  lw=1.2, label="evaluation episode return (argmax of F)")
    act_only = run.act_only_episodes
    if act_only:
        axes.plot([e.env_steps for e in act_only], [e.ret for e in act_only], "x", color="#16a085", ms=5,
                  label=f"act-only episodes, training off ({len(act_only)}, at the frozen step)")
    for k, restart in enumerate(run.restarts):
        axes.axvline(restart.env_steps, color="#555555", lw=1.0, ls=":",
                     label="policy restart (counters went back)" if k == 0 else None)
    axes.axhline(task.ZERO_TORQUE_RETURN, color="#333333", lw=0.8, ls="-.",
                 label=f"zero torque, random targets ({task.ZERO_TORQUE_RETURN})")
    if rounds:  # the rounds' fixed targets are easier for zero torque than the average target
        axes.axhline(task.ZERO_TORQUE_ROUND_RETURN, color="#8e44ad", lw=0.8, ls="-.",
                     label=f"zero torque, evaluation targets ({task.ZERO_TORQUE_ROUND_RETURN})")
    segment_ends = [report.env_steps for report in summary.faults[1:]] + [max(steps.max(initial=0), 1)]
    for k, (report, end) in enumerate(zip(summary.faults, segment_ends)):
        if report.threshold is not None:
            axes.hlines(report.threshold, report.env_steps, end, color="#e67e22", lw=1.0, ls="--",
                        label="recovery threshold (reference level - 10 % of its margin over zero torque)"
                        if k == 0 else None)
    for k, detection in enumerate(run.detections):
        axes.axvline(detection.env_steps, color="#e67e22", lw=1.5, ls=":",
                     label="fault monitor: change detected" if k == 0 else None)
        axes.annotate(f"detected: {detection.kind}", (detection.env_steps, 0.0), xycoords=("data", "axes fraction"),
                      xytext=(3, 4), textcoords="offset points", rotation=90, va="bottom", ha="left", fontsize=8,
                      color="#e67e22")
    for report in summary.faults:
        axes.axvline(report.env_steps, color="#c0392b", lw=1.5, ls="--")
        axes.annotate(f"fault: {report.event.fault}", (report.env_steps, 1.0),
                      xycoords=("data", "axes fraction"), xytext=(-3, -4), textcoords="offset points",
                      rotation=90, va="top", ha="right",
                      fontsize=8, color="#c0392b")
    # The y-range fits the learned policy (dual phase and evaluations); warm-up episodes below it are clipped.
    learned = [e.ret for e in run.training_episodes if e.phase == "dual"] + [e.ret for e in (rounds or evaluation)]
    if learned:
        low = min(float(np.percentile(learned, 2)), task.ZERO_TORQUE_RETURN) - 1.0
        high = max(learned) + 1.0
        if returns.size and returns.min() < low:
            axes.set_title("warm-up returns below the axis are clipped", loc="right", fontsize=8, color="#7f7f7f")
        axes.set_ylim(low, high)
    axes.set_xlabel("env steps")
    axes.set_ylabel("episode return (dense Reacher-v5)")
    axes.set_title(f"Learning curve: {run.bag.resolve().parent.name}/{run.bag.name}")
    axes.grid(alpha=0.3)
    axes.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=8)  # below: the curve stays clear
    figure.tight_layout()
    figure.savefig(path)
