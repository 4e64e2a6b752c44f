"""A rendered clip of the arm before and after each fault switch, replayed from a bag (MuJoCo offscreen, no ROS).

Evaluation episodes run on fixed targets (round i's episode k on reset seed eval_seed + k), so the same
target can be shown side by side: for each fault switch, the last evaluation round before it
("before"), the first one after it ("right after") and the last one before the next switch or the
end ("adapted"), `ROWS` episodes of each played one after another. A bag without evaluation episodes
shows training episodes instead. Each episode's states are the recorded joint_states and target
messages whose sim-time stamps fall in the episode (its record's sim_time is its last state's stamp);
they are set into gymnasium's reacher.xml (sim_bridge.physics.MODEL_PATH) and rendered with
mujoco.Renderer, the fingertip's path so far drawn as a trail.

Rendering needs OpenGL: write_clip() renders in a child process (`python -m winflow_ros.clip`) with
MUJOCO_GL=egl, then osmesa (MuJoCo picks its GL backend at import, and a broken driver cannot take the
caller down); where neither works it returns the reason in one line and writes nothing.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from winflow_common.graph import EPISODES, JOINT_STATES, TARGET, EpisodeRecord, RecordError
from winflow_ros.env import task

CLIP_MP4 = "arm_clip.mp4"
CLIP_STRIP = "arm_clip.png"  # one still per switch and column: each episode's last frame with its path
GL_BACKENDS = ("egl", "osmesa")
ROWS = 3  # episodes (fixed targets) per column
FPS = 25  # one recorded state per frame: half real time (a control step is 0.02 s)
PANEL_WIDTH, PANEL_HEIGHT = 288, 288  # square: the arena seen from above
LABEL_HEIGHT = 64  # px of text above each panel (frame heights stay multiples of 16 for H.264)
CONTROL_PERIOD_NS = 20_000_000
EPISODE_SPAN_NS = task.EPISODE_STEPS * CONTROL_PERIOD_NS  # from an episode's reset state to its last state
RENDER_TIMEOUT = 600.0  # s for the child process
TRAIL_RGBA = (0.95, 0.6, 0.1, 1.0)


class ClipError(Exception):
    """No clip can be made from this bag (the message says why)."""


@dataclass(frozen=True)
class Switch:
    """One fault switch, as the analysis places it: its label, env step and wall-clock time."""

    label: str
    env_steps: int
    time: float


@dataclass(frozen=True)
class Column:
    """One side of the comparison: a title and the episodes it plays, row by row."""

    title: str
    episodes: tuple[EpisodeRecord, ...]


@dataclass(frozen=True)
class ClipResult:
    mp4: Path
    strip: Path
    frames: int
    clip_seconds: float  # length of the MP4
    render_seconds: float  # wall time of reading, rendering and encoding
    backend: str


# ---- which episodes ------------------------------------------------------------------------------


def read_episode_records(bag: Path) -> list[EpisodeRecord]:
    """Every well-formed learning/episode record with a sim time, in wall-clock order."""
    records = []
    with _reader(bag) as reader:
        connections = [c for c in reader.connections if c.topic.endswith("/" + EPISODES.name)]
        for connection, timestamp, raw in reader.messages(connections=connections):
            try:
                record = EpisodeRecord.from_json(reader.deserialize(raw, connection.msgtype).data)
            except RecordError:
                continue
            if record.sim_time is not None:
                if not math.isfinite(record.wall_time):  # an older record: the bag's receive time
                    record = replace(record, wall_time=timestamp * 1e-9)
                records.append(record)
    return sorted(records, key=lambda r: r.wall_time)


def _rounds(records: list[EpisodeRecord]) -> list[tuple[EpisodeRecord, ...]]:
    """Evaluation rounds: consecutive evaluation episodes of one round, by index (older bags: one each)."""
    groups: list[list[EpisodeRecord]] = []
    for record in (r for r in records if r.evaluation):
        same_round = (groups and record.evaluation_round is not None
                      and groups[-1][0].evaluation_round == record.evaluation_round)
        if same_round:
            groups[-1].append(record)
        else:
            groups.append([record])
    return [tuple(sorted(g, key=lambda r: r.evaluation_index or 0)) for g in groups]


def _column(title: str, records: list[EpisodeRecord], start: float, end: float, rows: int, last: bool
            ) -> Column | None:
    """The first or last evaluation round between two wall times, else as many training episodes there."""
    inside = [r for r in records if start < r.wall_time < end]
    rounds = _rounds(inside)
    if rounds:
        return Column(title, (rounds[-1] if last else rounds[0])[:rows])
    training = [r for r in inside if r.training and not r.evaluation and r.phase != "pretrain"]
    chosen = training[-rows:] if last else training[:rows]
    return Column(title, tuple(chosen)) if chosen else None


def choose_columns(records: list[EpisodeRecord], switches: Sequence[Switch], rows: int = ROWS
                   ) -> list[tuple[str, list[Column]]]:
    """Per switch (its label) the columns before / right after / adapted; with no switch one column, the end."""
    if not records:
        raise ClipError("the bag has no episode records with a sim time")
    if not switches:
        end = _column("end of the run", records, -math.inf, math.inf, rows, last=True)
        return [("no fault switch", [end])] if end is not None else []
    result = []
    for k, switch in enumerate(switches):
        start = switches[k - 1].time if k else -math.inf
        end = switches[k + 1].time if k + 1 < len(switches) else math.inf
        columns = [_column("before the switch", records, start, switch.time, rows, last=True),
                   _column("right after the switch", records, switch.time, end, rows, last=False),
                   _column("adapted (end of its segment)", records, switch.time, end, rows, last=True)]
        if columns[1] is not None and columns[2] is not None and columns[1].episodes == columns[2].episodes:
            columns.pop()  # one round after the switch: right after is all there is
        chosen = [c for c in columns if c is not None]
        if chosen:
            result.append((switch.label, chosen))
    return result


# ---- recorded states -----------------------------------------------------------------------------


def _reader(bag: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    return AnyReader([Path(bag)], default_typestore=get_typestore(Stores.ROS2_JAZZY))


def episode_states(bag: Path, records: Sequence[EpisodeRecord], all_records: Sequence[EpisodeRecord]
                   ) -> dict[tuple[float, int], np.ndarray]:
    """Per episode (keyed by wall time and env steps) its states as an (n, 4) array: joint0, joint1, target x, y.

    Only the messages received between the previous record and shortly after this one are read, so a
    restarted sim's repeated stamps cannot mix episodes and a long bag is not read whole.
    """
    wall_times = [r.wall_time for r in all_records]
    found: dict[tuple[float, int], np.ndarray] = {}
    with _reader(bag) as reader:
        joints = [c for c in reader.connections if c.topic.endswith("/" + JOINT_STATES.name)]
        targets = [c for c in reader.connections if c.topic.endswith("/" + TARGET.name)]
        if not joints or not targets:
            raise ClipError(f"the bag has no {JOINT_STATES.name} or {TARGET.name} topic to replay")
        for record in records:
            index = wall_times.index(record.wall_time)
            start = (wall_times[index - 1] if index > 0 else record.wall_time - 120.0) - 1.0
            stop = record.wall_time + 2.0
            last_ns = round(record.sim_time * 1e9)
            first_ns = last_ns - EPISODE_SPAN_NS
            positions: dict[int, tuple[float, float]] = {}
            goals: dict[int, tuple[float, float]] = {}
            for connection, _, raw in reader.messages(connections=joints + targets, start=int(start * 1e9),
                                                      stop=int(stop * 1e9)):
                msg = reader.deserialize(raw, connection.msgtype)
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                if not first_ns - CONTROL_PERIOD_NS // 2 <= stamp <= last_ns + CONTROL_PERIOD_NS // 2:
                    continue
                if connection in joints:
                    positions[stamp] = (float(msg.position[0]), float(msg.position[1]))
                else:
                    goals[stamp] = (float(msg.point.x), float(msg.point.y))
            stamps = sorted(set(positions) & set(goals))
            if len(stamps) >= 2:
                found[(record.wall_time, record.env_steps)] = np.array([positions[s] + goals[s] for s in stamps])
    return found


# ---- rendering -----------------------------------------------------------------------------------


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


def report_lines(result: ClipResult | None, why_not: str = "") -> list[str]:
    """The report's lines for the clip: the still strip embedded, the MP4 linked; or why there is none."""
    if result is None:
        return [f"No clip of the arm: {why_not}."]
    return [f"![the arm before and after each fault switch]({result.strip.name})", "",
            f"The arm replayed from the bag ([{result.mp4.name}]({result.mp4.name}), {result.clip_seconds:.0f} s at "
            "half real time; the picture: each first episode's last frame): per fault switch the last evaluation "
            "round before it, the first after it and the last of its segment (training episodes where a segment has "
            "no round, as labelled), side by side on the same fixed targets (red); the fingertip's path in orange."]


# ---- in a child process, with a GL fallback ------------------------------------------------------


def _run_child(command: list[str], env: dict[str, str], timeout: float) -> tuple[int | None, str, list[str]]:
    """Run the renderer; its progress lines go on to stdout as they come, its other stderr lines are
    returned (the last says why it failed). Exit code None: killed after `timeout` s."""
    child = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=Path(__file__).resolve().parents[1])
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
        with _reader(bag) as reader:
            names = {c.topic for c in reader.connections}
    except Exception as error:  # noqa: BLE001 - the analysis reports a damaged bag itself
        return None, f"the bag cannot be read ({type(error).__name__})"
    missing = [t.name for t in (JOINT_STATES, TARGET) if not any(n.endswith("/" + t.name) for n in names)]
    if missing:  # no child process for a bag without the arm (a bag of records only)
        return None, f"the bag has no {' or '.join(missing)} topic to replay"
    reasons = []
    for backend in GL_BACKENDS:
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        command = [sys.executable, "-m", "winflow_ros.clip", str(bag), "--out", str(out_dir), "--rows", str(rows),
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
    parser = argparse.ArgumentParser(prog="python -m winflow_ros.clip", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="folder for arm_clip.mp4 and arm_clip.png")
    parser.add_argument("--rows", type=int, default=ROWS, help="episodes per column")
    parser.add_argument("--switches", help="JSON list of {label, env_steps, time}; default: the analysis' switches")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line (for write_clip)")
    args = parser.parse_args(argv)
    try:
        if args.switches is None:
            from winflow_ros.analysis import BagError, clip_switches, read_bag, summarize

            try:
                switches = clip_switches(summarize(read_bag(args.bag)))
            except BagError as error:
                raise ClipError(str(error)) from None
        else:
            switches = [Switch(**s) for s in json.loads(args.switches)]
        from winflow_common.progress import Progress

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
