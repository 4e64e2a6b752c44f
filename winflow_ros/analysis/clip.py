"""A rendered clip of the arm before and after each fault switch, replayed from a bag (MuJoCo offscreen, no ROS).

For each fault switch the clip plays the last evaluation round before it, the first after it and the
last of its segment side by side on the same fixed targets (winflow_ros.analysis.clip_episodes chooses
them, winflow_ros.analysis.clip_render draws them).

Rendering needs OpenGL: write_clip() renders in a child process (`python -m winflow_ros.analysis.clip`)
with MUJOCO_GL=egl, then osmesa (MuJoCo picks its GL backend at import, and a broken driver cannot take
the caller down); where neither works it returns the reason in one line and writes nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from winflow_common.graph import JOINT_STATES, TARGET
from winflow_common.progress import Progress
from winflow_ros.analysis.bag_reader import matches_topic, open_bag, read_bag
from winflow_ros.analysis.clip_episodes import ROWS, ClipError, Switch
from winflow_ros.analysis.clip_render import ClipResult, render_clip
from winflow_ros.analysis.records import BagError
from winflow_ros.analysis.summary import Summary, fault_label, summarize

GL_BACKENDS = ("egl", "osmesa")
RENDER_TIMEOUT = 600.0  # s for the child process


def clip_switches(summary: Summary) -> list[Switch]:
    """The fault switches as the clip shows them: label with settings, env step, time."""
    return [Switch(label=fault_label(r.event), env_steps=r.env_steps, time=r.event.time) for r in summary.faults]


def report_lines(result: ClipResult | None, why_not: str = "") -> list[str]:
    """The report's lines for the clip: the still strip embedded, the MP4 linked; or why there is none."""
    if result is None:
        return [f"No clip of the arm: {why_not}."]
    return [f"![the arm before and after each fault switch]({result.strip.name})", "",
            f"The arm replayed from the bag ([{result.mp4.name}]({result.mp4.name}), {result.clip_seconds:.0f} s at "
            "half real time; the picture: each first episode's last frame): per fault switch the last evaluation "
            "round before it, the first after it and the last of its segment (training episodes where a segment has "
            "no round, as labelled), side by side on the same fixed targets (red); the fingertip's path in orange."]


def _run_child(command: list[str], env: dict[str, str], timeout: float) -> tuple[int | None, str, list[str]]:
    """Run the renderer; its progress lines go on to stdout as they come, its other stderr lines are
    returned (the last says why it failed). Exit code None: killed after `timeout` s."""
    child = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=Path(__file__).resolve().parents[2])
    messages: list[str] = []

    def relay() -> None:
        for line in child.stderr:
            if line.startswith("[clip]"):
                print(line.rstrip(), flush=True)
            elif line.strip():
                messages.append(line.strip())

    output: list[str] = []
    readers = [threading.Thread(target=relay, daemon=True),
               threading.Thread(target=lambda: output.append(child.stdout.read()), daemon=True)]
    for reader in readers:
        reader.start()
    try:
        child.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        child.kill()
        child.wait()
        return None, "", messages
    for reader in readers:
        reader.join(timeout=5.0)
    return child.returncode, "".join(output), messages


def write_clip(bag: Path, out_dir: Path, switches: Sequence[Switch], rows: int = ROWS,
               timeout: float = RENDER_TIMEOUT) -> tuple[ClipResult | None, str]:
    """Render the clip in a child process, MUJOCO_GL=egl then osmesa; (result, '') or (None, why not, one line)."""
    try:
        with open_bag(bag) as reader:
            names = {c.topic for c in reader.connections}
    except Exception as error:  # noqa: BLE001 - the analysis reports a damaged bag itself
        return None, f"the bag cannot be read ({type(error).__name__})"
    missing = [t.name for t in (JOINT_STATES, TARGET) if not any(matches_topic(n, t.name) for n in names)]
    if missing:  # no child process for a bag without the arm (a bag of records only)
        return None, f"the bag has no {' or '.join(missing)} topic to replay"
    reasons = []
    for backend in GL_BACKENDS:
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        command = [sys.executable, "-m", "winflow_ros.analysis.clip", str(bag), "--out", str(out_dir), "--rows", str(rows),
                   "--switches", json.dumps([s.__dict__ for s in switches]), "--json"]
        code, stdout, messages = _run_child(command, env, timeout)
        if code is None:
            reasons.append(f"{backend}: no clip within {timeout:.0f} s")
            continue
        if code == 0:
            values = json.loads(stdout.strip().splitlines()[-1])
            return ClipResult(**{**values, "mp4": Path(values["mp4"]), "strip": Path(values["strip"])}), ""
        last = (messages or [f"exit code {code}"])[-1]
        if code == 3:  # the bag, not GL: another backend cannot help
            return None, last
        reasons.append(f"{backend}: {last}")
    return None, "no OpenGL for offscreen rendering (" + "; ".join(reasons) + ")"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m winflow_ros.analysis.clip", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="folder for arm_clip.mp4 and arm_clip.png")
    parser.add_argument("--rows", type=int, default=ROWS, help="episodes per column")
    parser.add_argument("--switches", help="JSON list of {label, env_steps, time}; default: the analysis' switches")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line (for write_clip)")
    args = parser.parse_args(argv)
    try:
        if args.switches is None:
            try:
                switches = clip_switches(summarize(read_bag(args.bag)))
            except BagError as error:
                raise ClipError(str(error)) from None
        else:
            switches = [Switch(**s) for s in json.loads(args.switches)]
        with Progress("clip", unit="frames", stream=sys.stderr) as bar:
            result = render_clip(args.bag, switches, args.out, args.rows, progress=bar.update)
    except ClipError as error:
        print(f"clip: {error}", file=sys.stderr)
        return 3
    if args.json:
        print(json.dumps({**result.__dict__, "mp4": str(result.mp4), "strip": str(result.strip)}))
    else:
        print(f"wrote {result.mp4} ({result.clip_seconds:.1f} s, {result.frames} frames) and {result.strip} "
              f"in {result.render_seconds:.1f} s ({result.backend or 'default GL'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
