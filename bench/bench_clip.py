"""Rendering cost of the arm's clip: wall seconds per second of clip, and per frame, in one run.

Renders the clip of a bag with winflow_ros.analysis.clip_render.render_clip (read the episodes' states, render every
panel offscreen, label, encode the MP4, write the still strip) and prints the totals, then times the
panels alone (ArmRenderer.render) on the same states. Without --bag it uses test_clip's designed bag
(4 evaluation rounds of 2 episodes, one fault switch: 3 columns x 2 episodes).

    MUJOCO_GL=egl .venv/bin/python bench/bench_clip.py [--bag runs/<run>/bag] [--rows 3]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO_ROOT), str(REPO_ROOT / "test")]
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)

from winflow_ros.analysis import clip, clip_episodes, clip_render  # noqa: E402
from winflow_ros.analysis.bag_reader import read_bag  # noqa: E402
from winflow_ros.analysis.summary import summarize  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bag", type=Path, help="a run's bag (default: test_clip's designed bag)")
    parser.add_argument("--rows", type=int, default=clip_episodes.ROWS)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        bag = args.bag
        if bag is None:
            from test_clip import ROWS, designed_bag

            bag, args.rows = designed_bag(Path(folder) / "bag"), ROWS
        switches = clip.clip_switches(summarize(read_bag(bag)))
        result = clip_render.render_clip(bag, switches, Path(folder) / "out", rows=args.rows)
        records = clip_episodes.read_episode_records(bag)
        chosen = [r for _, columns in clip_episodes.choose_columns(records, switches, args.rows) for c in columns
                  for r in c.episodes]
        states = list(clip_episodes.episode_states(bag, chosen, records).values())
        renderer = clip_render.ArmRenderer()
        started, panels = time.perf_counter(), 0
        for replay in states:
            tips = renderer.fingertips(replay)
            for at in range(len(replay)):
                renderer.render(replay[at], tips[:at])
                panels += 1
        panel_seconds = time.perf_counter() - started
        renderer.close()
    print(f"bag {bag if args.bag else 'designed (test_clip)'}, MUJOCO_GL={os.environ['MUJOCO_GL']}, "
          f"{len(switches)} switch(es), {result.frames} frames of {3 * clip_render.PANEL_WIDTH}x"
          f"{clip_render.PANEL_HEIGHT + clip_render.LABEL_HEIGHT} at {clip_render.FPS} fps = {result.clip_seconds:.2f} s of clip")
    print(f"whole clip (read, render, label, encode, strip): {result.render_seconds:.2f} s = "
          f"{result.render_seconds / result.clip_seconds:.2f} s per second of clip, "
          f"{1000 * result.render_seconds / result.frames:.1f} ms per frame")
    print(f"panels alone: {panels} in {panel_seconds:.2f} s = {1000 * panel_seconds / panels:.1f} ms per "
          f"{clip_render.PANEL_WIDTH}x{clip_render.PANEL_HEIGHT} panel")


if __name__ == "__main__":
    main()
