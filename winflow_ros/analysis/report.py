"""The markdown report of a run (report.md): its size, phases, one row per fault switch, final performance,
definitions (no ROS). The main job appends its Run section (RUN_SECTION) after it."""
from __future__ import annotations

import numpy as np

from winflow_ros.analysis.records import RunLog
from winflow_ros.analysis.summary import Summary, fault_label
from winflow_ros.env import task

RUN_SECTION = "\n## Run\n"  # the main job's section at the end of its report (the command, run.json, logs)


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def markdown(run: RunLog, summary: Summary, png_name: str) -> str:
    """The report: run size, phases, one row per fault switch, final performance, definitions."""
    last = run.training_episodes[-1]
    evaluation_count = len(run.evaluation_episodes)
    unit = "ep." if summary.unit == "episodes" else "rounds"
    series = (f"the {summary.series} episodes" + (" (argmax of F, not trained on)" if summary.series == "evaluation"
                                                   else " (the stochastic policy, as it acted; the bag has no "
                                                        "evaluation episodes)"))
    lines = [
        f"# WINFlowNets run report: `{run.bag.resolve().parent.name}/{run.bag.name}`",
        "",
        f"![learning curve]({png_name})",
        "",
        f"- bag: `{run.bag}`",
        f"- episodes: {len(run.training_episodes)}, env steps: {last.env_steps}"
        + (f", evaluation episodes: {evaluation_count}" if evaluation_count else "")
        + (f", pretrain episodes (G's data, not counted): {run.pretrain_episodes}" if run.pretrain_episodes else "")
        + (f", skipped malformed records: {run.skipped_records}" if run.skipped_records else ""),
        f"- fault events in bag: {len(run.fault_events)}, fault switches: {len(summary.faults)}",
        *([f"- recovered from an unclosed bag (its writer was killed): {run.recovery}; read from the copy "
           f"`{run.bag}`, the bag itself is unchanged"] if run.recovery else []),
        *(["- the records carry no sim time (an older bag): episodes and fault events are ordered by wall time"]
          if run.timeline != "sim time" else []),
        *([f"- act-only episodes (training off: argmax of F, nothing stored, not in any figure below): "
           f"{len(run.act_only_episodes)}, mean return {np.mean([e.ret for e in run.act_only_episodes]):.2f}"]
          if run.act_only_episodes else []),
        *[f"- policy restart at env step {r.env_steps}: its counters went back from {r.from_agent_steps} to "
          f"{r.to_agent_steps} env steps ({'a fresh agent' if r.to_agent_steps == 0 else 'resumed from a checkpoint'}); "
          "the env-step axis goes on from the last episode before it" for r in run.restarts],
        "",
        "## Phases",
        "",
        "| phase | env steps |",
        "| --- | --- |",
        *[f"| {phase} | {start} - {end} |" for phase, start, end in summary.phases],
        "",
        "## Fault switches",
        "",
        f"Returns before and after each switch and the steps to recover are computed from {series}.",
        "",
    ]
    if summary.faults:
        lines += [
            f"| # | fault | env step | detected after (env steps) | return before (last {summary.window} {unit}, mean ± std) "
            f"| return after (first {summary.window} {unit}) | return at segment end (last {summary.window} {unit}) "
            "| reference level | recovery threshold | steps to recover |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for k, r in enumerate(summary.faults, 1):
            before = "n/a" if r.pre_mean is None else f"{r.pre_mean:.2f} ± {r.pre_std:.2f} (n={r.pre_count})"
            after = "n/a" if r.post_first_mean is None else f"{r.post_first_mean:.2f} (n={r.post_first_count})"
            end = "n/a" if r.segment_last_mean is None else f"{r.segment_last_mean:.2f} (n={r.segment_last_count})"
            if r.steps_to_recover is not None:
                recover = str(r.steps_to_recover)
            elif r.reference is None:
                recover = "n/a (no episode before the fault)" if r.event.fault == "none" else "n/a (no reference level)"
            else:
                recover = f"not recovered ({r.post_count} episodes after the switch)"
            detected = "not detected" if r.detection_delay is None else str(r.detection_delay)
            reference = "n/a" if r.reference is None else f"{r.reference:.2f} ({r.reference_kind})"
            lines.append(f"| {k} | {fault_label(r.event)} | {r.env_steps} | {detected} | {before} | {after} | {end} | "
                         f"{reference} | {_number(r.threshold)} | {recover} |")
        lines += ["", f"Detections before the first switch (false alarms): {summary.false_alarms}; all detections: "
                  + (", ".join(f"{d.kind} at {d.env_steps}" for d in run.detections) or "none") + "."]
    else:
        lines.append("No fault switch in this bag.")
    lines += [
        "",
        "## Final performance",
        "",
        f"Mean return of the last {summary.final_count} {summary.series} {summary.unit}: "
        f"**{summary.final_mean:.2f} ± {summary.final_std:.2f}** (std), phase `{last.phase}`"
        + (", last losses: " + ", ".join(f"{k}={v:.4g}" for k, v in sorted(last.losses.items()))
           if last.losses else "") + ".",
        "",
        f"Returns are dense Reacher-v5 returns of {series}.",
        "",
        "## Definitions",
        "",
        f"Recovery ({summary.series} {summary.unit}): with W = {summary.window} {summary.unit}, the arm has recovered at the "
        "first post-switch episode from which on the mean return of every W consecutive post-switch episodes "
        "stays at or above the recovery threshold (a window that touches it and falls back is no recovery): "
        f"R - {summary.tolerance:g} × (R - Z) for a reference level R above the zero-torque level "
        f"Z = {task.ZERO_TORQUE_RETURN}, else R - {summary.tolerance:g} × |R|. After a switch into a fault, R is "
        "the level a fresh learner (SB3 SAC) reaches on that broken arm (docs/benchmarks.md, "
        "\"Reference levels on the broken arm\"); a damaged arm cannot reach its intact level again. After a "
        "repair (a switch to none), R is the level before the first fault (mean of its last W episodes). "
        "Steps to recover = env steps at the end of that episode minus env steps at the switch (so at least "
        "W episodes); 'not recovered' if it does not happen before the next switch or the end of the bag. "
        "Detected after = env steps of the policy's first `learning/adaptation` detection after the switch "
        "minus those of the switch. "
        "The env step of a switch is that of the last training episode that ended before it.",
        "",
    ]
    return "\n".join(lines)
