"""The main job's report: the analysis of its bag, the Run section (the command) and a summary on stdout."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from winflow_ros.analysis.cli import analyze
from winflow_ros.analysis.records import BagError
from winflow_ros.analysis.report import RUN_SECTION
from winflow_ros.analysis.summary import Summary


def write_report(out: Path, clip: bool) -> bool:
    """Report the run in `out` (its bag, run.json) into `out`; False when there is no bag or no report of it."""
    bag = out / "bag"
    if not bag.exists():
        return False
    try:
        png, report, summary = analyze(bag, out, clip=clip)
    except BagError as error:
        print(f"[main_job] error: no report: {error}", file=sys.stderr)
        return False
    with open(report, "a") as stream:
        stream.write(f"{RUN_SECTION}\n```\n{json.loads((out / 'run.json').read_text())['command']}\n```\n\n"
                     f"Node processes and their parameters: `run.json`; logs: `logs/`.\n")
    print(f"[main_job] report {report}, learning curve {png}")
    print_summary(summary)
    return True


def print_summary(summary: Summary) -> None:
    """Each fault's detection and recovery, the false alarms and the final performance, one line each."""
    for fault in summary.faults:
        detected = ("not detected" if fault.detection_delay is None
                    else f"detected after {fault.detection_delay} steps")
        if fault.reference is None:
            recovered = "no reference level to recover to"
        elif fault.steps_to_recover is None:
            recovered = f"not recovered to {fault.threshold:.2f} ({fault.reference_kind} level {fault.reference:.2f})"
        else:
            recovered = (f"recovered to {fault.threshold:.2f} ({fault.reference_kind} level {fault.reference:.2f}) "
                         f"in {fault.steps_to_recover} steps")
        print(f"[main_job] fault {fault.event.fault} at {fault.env_steps} steps: {detected}, {recovered}")
    if summary.false_alarms:
        print(f"[main_job] fault monitor: {summary.false_alarms} detection(s) before the first fault (false alarms)")
    print(f"[main_job] final performance {summary.final_mean:.2f} ± {summary.final_std:.2f} "
          f"(last {summary.final_count} {summary.series} {summary.unit})")
