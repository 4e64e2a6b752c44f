"""Rendering the arm's clip: gymnasium's reacher.xml posed from recorded states, MP4 and still strip (MuJoCo offscreen).

The chosen episodes' states (winflow_ros.analysis.clip_episodes) are set into gymnasium's reacher.xml
(sim_bridge.physics.MODEL_PATH) and rendered with mujoco.Renderer from above, the fingertip's path so
far drawn as a trail, one labelled panel per column, side by side. MuJoCo must already use a working
GL backend (winflow_ros.analysis.clip runs this in a child process with one).
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from winflow_common.graph import EpisodeRecord
from winflow_ros.analysis.clip_episodes import ROWS, ClipError, Column, Switch, choose_columns, episode_states, read_episode_records

CLIP_MP4 = "arm_clip.mp4"
CLIP_STRIP = "arm_clip.png"  # one still per switch and column: each episode's last frame with its path
FPS = 25  # one recorded state per frame: half real time (a control step is 0.02 s)
PANEL_WIDTH, PANEL_HEIGHT = 288, 288  # square: the arena seen from above
LABEL_HEIGHT = 64  # px of text above each panel (frame heights stay multiples of 16 for H.264)
TRAIL_RGBA = (0.95, 0.6, 0.1, 1.0)


@dataclass(frozen=True)
class ClipResult:
    mp4: Path
    strip: Path
    frames: int
    clip_seconds: float  # length of the MP4
    render_seconds: float  # wall time of reading, rendering and encoding
    backend: str


class ArmRenderer:
    """gymnasium's reacher.xml posed from recorded states, rendered offscreen from above."""

    def __init__(self, width: int = PANEL_WIDTH, height: int = PANEL_HEIGHT) -> None:
        import mujoco

        from sim_bridge.physics import MODEL_PATH

        self._mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
        self.data = mujoco.MjData(self.model)
        self._renderer = mujoco.Renderer(self.model, height, width)
        self._qpos = [self.model.jnt_qposadr[self.model.joint(name).id]
                      for name in ("joint0", "joint1", "target_x", "target_y")]
        self._tip = self.model.body("fingertip").id
        self.camera = mujoco.MjvCamera()
        self.camera.lookat[:] = (0.0, 0.0, 0.0)
        self.camera.distance, self.camera.elevation, self.camera.azimuth = 0.8, -90.0, 90.0  # the arena, from above

    def fingertips(self, states: np.ndarray) -> np.ndarray:
        """(n, 3) fingertip positions of the states (the model's forward kinematics)."""
        tips = []
        for row in states:
            self.data.qpos[self._qpos] = row
            self._mujoco.mj_kinematics(self.model, self.data)
            tips.append(self.data.xpos[self._tip].copy())
        return np.array(tips)

    def render(self, state: np.ndarray, trail: np.ndarray) -> np.ndarray:
        """RGB image (height, width, 3) of one state (joint0, joint1, target x, y), the trail's points drawn."""
        mujoco = self._mujoco
        self.data.qpos[self._qpos] = state
        mujoco.mj_kinematics(self.model, self.data)
        self._renderer.update_scene(self.data, camera=self.camera)
        scene = self._renderer.scene
        for position in trail:
            if scene.ngeom >= scene.maxgeom:
                break
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.003, 0, 0]),
                                position, np.eye(3).ravel(), np.array(TRAIL_RGBA, dtype=np.float32))
            scene.ngeom += 1
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()


@lru_cache(maxsize=64)
def _label_band(lines: tuple[str, ...], width: int = PANEL_WIDTH) -> np.ndarray:
    """A white band with the text lines, to go above a panel (one per panel and episode, not per frame)."""
    from PIL import Image, ImageDraw, ImageFont

    band = Image.new("RGB", (width, LABEL_HEIGHT), "white")
    draw = ImageDraw.Draw(band)
    font = ImageFont.load_default(size=12)
    for k, line in enumerate(lines):
        draw.text((6, 4 + 15 * k), line, fill=(20, 20, 20), font=font)
    return np.asarray(band)


def _panel_lines(column: Column, label: str, record: EpisodeRecord) -> tuple[str, ...]:
    where = (f"evaluation round {record.evaluation_round}, target {record.evaluation_index}"
             if record.evaluation_round is not None
             else "evaluation episode" if record.evaluation else "training episode (sampled actions)")
    return column.title, label, f"env step {record.env_steps}, return {record.episode_return:.2f}", where


def render_clip(bag: Path, switches: Sequence[Switch], out_dir: Path, rows: int = ROWS,
                progress: Callable[[int, int], None] | None = None) -> ClipResult:
    """Write CLIP_MP4 and CLIP_STRIP into out_dir (mujoco must already use a working GL backend)."""
    import imageio.v2 as imageio
    from PIL import Image

    started = time.perf_counter()
    records = read_episode_records(bag)
    plan = choose_columns(records, switches, rows)
    chosen = [r for _, columns in plan for c in columns for r in c.episodes]
    states = episode_states(bag, chosen, records)
    key = lambda r: (r.wall_time, r.env_steps)  # noqa: E731 - how episode_states names an episode
    sections = []  # (label, columns, rows of (record or None per column))
    for label, columns in plan:
        depth = max(len(c.episodes) for c in columns)
        table = [[c.episodes[i] if i < len(c.episodes) and key(c.episodes[i]) in states else None for c in columns]
                 for i in range(depth)]
        table = [row for row in table if any(row)]
        if table:
            sections.append((label, columns, table))
    if not sections:
        raise ClipError("no chosen episode has its joint_states and target in the bag")
    hold = FPS // 5  # frames on each episode's last pose
    total = sum(hold + max(len(states[key(r)]) for r in row if r) for _, _, table in sections for row in table)
    renderer = ArmRenderer()
    out_dir.mkdir(parents=True, exist_ok=True)
    mp4, strip = out_dir / CLIP_MP4, out_dir / CLIP_STRIP
    blank = np.full((PANEL_HEIGHT, PANEL_WIDTH, 3), 235, dtype=np.uint8)
    stills = []
    frames = 0
    try:
        with imageio.get_writer(mp4, fps=FPS, codec="libx264", quality=7, macro_block_size=16) as writer:
            for label, columns, table in sections:
                for row_index, row in enumerate(table):
                    length = max(len(states[key(r)]) for r in row if r)
                    tips = [renderer.fingertips(states[key(r)]) if r else None for r in row]
                    for step in range(length + hold):
                        panels = []
                        for column, record, tip in zip(columns, row, tips):
                            if record is None:
                                panels.append(np.vstack([_label_band((column.title, label, "(not recorded)")),
                                                         blank]))
                                continue
                            replay = states[key(record)]
                            at = min(step, len(replay) - 1)
                            image = renderer.render(replay[at], tip[:at])
                            panels.append(np.vstack([_label_band(_panel_lines(column, label, record)), image]))
                        frame = np.hstack(panels)
                        if frame.shape[1] < 3 * PANEL_WIDTH:  # one layout size for the whole MP4
                            frame = np.hstack([frame, np.full((frame.shape[0], 3 * PANEL_WIDTH - frame.shape[1], 3),
                                                              255, dtype=np.uint8)])
                        writer.append_data(frame)
                        frames += 1
                        if progress:
                            progress(frames, total)
                    if row_index == 0:
                        stills.append(frame)
    finally:
        renderer.close()
    Image.fromarray(np.vstack(stills)).save(strip, optimize=True)
    return ClipResult(mp4=mp4, strip=strip, frames=frames, clip_seconds=frames / FPS,
                      render_seconds=time.perf_counter() - started, backend=os.environ.get("MUJOCO_GL", ""))
