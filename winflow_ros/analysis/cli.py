"""Bag -> learning-curve PNG + markdown report (rosbags + matplotlib, no rclpy).

`analyze BAG` (also `python -m winflow_ros.analysis BAG`): reads the bag (bag_reader), computes the
report's figures (summary, with the run metrics of metrics), draws the curve (learning_curve), writes
report.md (report) and summary.json, and embeds the arm's clip (clip). docs/policy.md, "analyze".
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

from winflow_common.atomic_file import atomic_write_bytes
from winflow_ros.analysis import learning_curve
from winflow_ros.analysis.bag_reader import read_bag, readable_bag
from winflow_ros.analysis.clip import clip_switches, report_lines, write_clip
from winflow_ros.analysis.records import BagError
from winflow_ros.analysis.report import RUN_SECTION, markdown
from winflow_ros.analysis.summary import Summary, summarize, summary_record

CURVE_PNG = "learning_curve.png"
REPORT_MD = "report.md"
SUMMARY_JSON = "summary.json"


def analyze(bag: Path, out_dir: Path, window: int = 10, tolerance: float = 0.1,
            final_episodes: int = 20, reference_levels: dict[str, float] | None = None,
            clip: bool = True) -> tuple[Path, Path, Summary]:
    """Read the bag, write the PNG, the markdown report and summary.json into out_dir; returns the first two and the summary.

    clip: also render the arm before and after each fault switch (winflow_ros.analysis.clip) and embed it. A
    report.md already in out_dir is replaced, its Run section (the main job's) kept.
    """
    given = Path(bag)
    bag, recovery = readable_bag(given, Path(out_dir))
    try:
        run = read_bag(bag)
    except BagError as error:
        if recovery is None:
            raise
        shutil.rmtree(bag, ignore_errors=True)  # the copy is of no use
        raise BagError(f"{given}: not closed by its writer; {recovery}; but the recovered bag: {error}") from None
    if recovery is not None:
        run = dataclasses.replace(run, recovery=recovery)
    summary = summarize(run, window=window, tolerance=tolerance, final_episodes=final_episodes,
                        reference_levels=reference_levels)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png, report = out_dir / CURVE_PNG, out_dir / REPORT_MD
    learning_curve.plot(run, summary, png)
    text = markdown(run, summary, png.name)
    if clip:
        result, why_not = write_clip(Path(bag), out_dir, clip_switches(summary))
        curve = f"![learning curve]({png.name})\n"
        text = text.replace(curve, curve + "\n" + "\n".join(report_lines(result, why_not)) + "\n", 1)
    previous = report.read_text() if report.exists() else ""
    if RUN_SECTION in previous:
        text = text.rstrip("\n") + "\n" + previous[previous.index(RUN_SECTION):]
    report.write_text(text)
    atomic_write_bytes(out_dir / SUMMARY_JSON, json.dumps(summary_record(run, summary), indent=2).encode())
    return png, report, summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="analyze", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path, help="rosbag2 bag directory")
    parser.add_argument("--out", type=Path, help="output directory (default: the bag's parent directory)")
    parser.add_argument("--window", type=int, default=10, help="episodes in the recovery moving average")
    parser.add_argument("--tolerance", type=float, default=0.1,
                        help="recovered when within this fraction of the pre-fault margin over zero torque")
    parser.add_argument("--final-episodes", type=int, default=20, help="episodes in the final performance")
    parser.add_argument("--no-clip", dest="clip", action="store_false",
                        help="no rendered clip of the arm (arm_clip.mp4, arm_clip.png) in the report")
    args = parser.parse_args(argv)
    out = args.out or args.bag.resolve().parent
    previous = (out / REPORT_MD).read_text() if (out / REPORT_MD).exists() else None
    try:
        png, report, summary = analyze(args.bag, out, args.window, args.tolerance, args.final_episodes,
                                       clip=args.clip)
    except (BagError, ValueError) as error:
        print(f"analyze: error: {error}", file=sys.stderr)
        return 2
    if previous is not None:
        kept = "; its Run section kept" if RUN_SECTION in previous else ""
        print(f"replaced the report.md that was in {out}{kept} (--out DIR writes elsewhere)")
    print(f"wrote {png} and {report}")
    print(f"final performance: {summary.final_mean:.2f} ± {summary.final_std:.2f} "
          f"(last {summary.final_count} {summary.series} {summary.unit}); fault switches: {len(summary.faults)}")
    return 0
