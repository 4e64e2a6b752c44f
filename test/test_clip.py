"""The arm's clip: episodes chosen around a fault switch, replayed from a real rosbag2 bag into MuJoCo and
rendered offscreen (EGL, else OSMesa); the report embeds it (real MuJoCo, real bags, no ROS)."""
from __future__ import annotations

import json
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from sim_bridge.physics import ReacherPhysics
from winflow_common.graph import EpisodeRecord, FaultEventRecord
from winflow_ros.analysis import cli, clip, clip_episodes, clip_render
from winflow_ros.analysis.bag_reader import read_bag
from winflow_ros.analysis.summary import summarize

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
STRING, JOINTS, POINT = "std_msgs/msg/String", "sensor_msgs/msg/JointState", "geometry_msgs/msg/PointStamped"
ROWS = 2  # evaluation episodes per round in the designed run
T0 = 1000.0


class BagWriter:
    """Writes what the sim and the policy publish: joint_states and target per state, the JSON records."""

    def __init__(self, path: Path) -> None:
        self.writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.connections: dict[str, object] = {}

    def write(self, topic: str, msgtype: str, message, wall_time: float) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=TYPESTORE)
        self.writer.write(self.connections[topic], int(wall_time * 1e9), TYPESTORE.serialize_cdr(message, msgtype))

    def state(self, state, wall_time: float, with_target: bool = True) -> None:
        types = TYPESTORE.types
        nanoseconds = round(state.time * 1e9)
        header = types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=nanoseconds // 10**9, nanosec=nanoseconds % 10**9),
            frame_id="world")
        self.write("/joint_states", JOINTS, types[JOINTS](
            header=header, name=["joint0", "joint1"], position=np.array(state.qpos), velocity=np.array(state.qvel),
            effort=np.array(state.joint_torque)), wall_time)
        if with_target:
            self.write("/target", POINT, types[POINT](
                header=header, point=types["geometry_msgs/msg/Point"](*map(float, state.target))), wall_time)

    def record(self, topic: str, text: str, wall_time: float) -> None:
        self.write(topic, STRING, TYPESTORE.types[STRING](data=text), wall_time)

    def close(self) -> None:
        self.writer.close()


def designed_bag(path: Path, with_target: bool = True) -> Path:
    """Four evaluation rounds of ROWS fixed-target episodes (1000 env steps apart), actuator damage between
    rounds 2 and 3. Each round's episodes push with a torque of their own (rounds 3 and 4 weaker, as if
    damaged), so the clip's columns show different motions from the same targets."""
    physics, bag, wall = ReacherPhysics(seed=0), BagWriter(path), T0
    bag.record("/fault_events", FaultEventRecord("none", {}, 0.0, wall_time=wall).to_json(), wall)
    for round_number in range(1, 5):
        if round_number == 3:
            wall += 1.0
            bag.record("/fault_events", FaultEventRecord("actuator_damage", {"actuator_damage.scale": 0.25},
                                                         physics.state().time, wall_time=wall).to_json(), wall)
        torque = (0.8, -0.5) if round_number < 3 else (0.2, -0.125)
        for index in range(ROWS):
            state = physics.reset(seed=100 + index)
            wall += 0.1
            bag.state(state, wall, with_target)
            episode_return = 0.0
            for _ in range(50):
                state = physics.step(torque)
                wall += 0.01
                bag.state(state, wall, with_target)
                episode_return -= float(np.linalg.norm(state.fingertip - state.target))
            wall += 0.01
            record = EpisodeRecord(episode=20 * round_number, env_steps=1000 * round_number,
                                   episode_return=episode_return, phase="dual", evaluation=True,
                                   evaluation_round=round_number, evaluation_index=index, sim_time=state.time,
                                   wall_time=wall)
            bag.record("/learning/episode", record.to_json(), wall)
        wall += 0.1  # a training episode between rounds (its states are not needed)
        bag.record("/learning/episode", EpisodeRecord(episode=20 * round_number + 1, env_steps=1000 * round_number + 50,
                                                      episode_return=-9.0, phase="dual", sim_time=state.time,
                                                      wall_time=wall).to_json(), wall)
    bag.close()
    return path


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return designed_bag(tmp_path_factory.mktemp("clip") / "bag")


def _switches(bag: Path) -> list[clip_episodes.Switch]:
    return clip.clip_switches(summarize(read_bag(bag)))


def test_the_columns_are_the_rounds_around_the_switch_on_the_same_targets(bag):
    [(label, columns)] = clip_episodes.choose_columns(clip_episodes.read_episode_records(bag), _switches(bag), rows=ROWS)
    assert label == "actuator_damage (scale=0.25)"
    assert [c.title for c in columns] == ["before the switch", "right after the switch", "adapted (end of its segment)"]
    assert [[(r.evaluation_round, r.evaluation_index) for r in c.episodes] for c in columns] == [
        [(2, 0), (2, 1)], [(3, 0), (3, 1)], [(4, 0), (4, 1)]]


def test_a_clip_replays_the_recorded_arm_in_mp4_and_a_still_strip(bag, tmp_path):
    result, why_not = clip.write_clip(bag, tmp_path, _switches(bag), rows=ROWS)
    assert result is not None, why_not
    assert result.backend in clip.GL_BACKENDS
    hold = clip_render.FPS // 5
    assert result.frames == ROWS * (51 + hold)  # the reset state and 50 steps per episode, then a short hold
    frames = np.array(imageio.mimread(result.mp4, memtest=False))
    height = clip_render.LABEL_HEIGHT + clip_render.PANEL_HEIGHT
    assert frames.shape == (result.frames, height, 3 * clip_render.PANEL_WIDTH, 3)
    arena = frames[:, clip_render.LABEL_HEIGHT:, :, :].astype(float)
    panels = [arena[:, :, k * clip_render.PANEL_WIDTH:(k + 1) * clip_render.PANEL_WIDTH] for k in range(3)]
    def changed(a: np.ndarray, b: np.ndarray) -> int:
        return int((np.abs(a - b).max(axis=-1) > 40).sum())  # pixels that differ beyond video compression

    # The arm moves within an episode, and the weaker push after the switch ends elsewhere than before it.
    assert changed(panels[0][50], panels[0][0]) > 300
    assert changed(panels[0][50], panels[1][50]) > 300
    assert changed(panels[1][50], panels[2][50]) < 30  # rounds 3 and 4 push alike
    strip = imageio.imread(result.strip)
    assert strip.shape == (height, 3 * clip_render.PANEL_WIDTH, 3)  # one switch: one row of stills


def test_the_report_embeds_the_clip_and_keeps_a_run_section(bag, tmp_path):
    (tmp_path / "report.md").write_text("# old\n\n## Run\n\n```\npython -m winflow_ros.main_job\n```\n")
    _, report, _ = cli.analyze(bag, tmp_path)
    text = report.read_text()
    assert f"![the arm before and after each fault switch]({clip_render.CLIP_STRIP})" in text
    assert f"[{clip_render.CLIP_MP4}]({clip_render.CLIP_MP4})" in text and (tmp_path / clip_render.CLIP_MP4).stat().st_size > 10_000
    assert text.count("## Run") == 1 and text.rstrip().endswith("```") and "# old" not in text
    assert json.loads((tmp_path / "summary.json").read_text())["fault"] == "actuator_damage"


def test_without_the_clip_option_or_the_arm_topics_there_is_no_clip(bag, tmp_path):
    _, report, _ = cli.analyze(bag, tmp_path / "off", clip=False)
    assert "arm_clip" not in report.read_text() and not (tmp_path / "off" / clip_render.CLIP_MP4).exists()
    no_target = designed_bag(tmp_path / "no_target_bag", with_target=False)
    _, report, _ = cli.analyze(no_target, tmp_path / "no_target")
    assert "No clip of the arm: the bag has no target topic to replay." in report.read_text()
    assert not (tmp_path / "no_target" / clip_render.CLIP_MP4).exists()


def test_without_a_round_before_the_switch_the_training_episodes_before_it_are_shown():
    """A short run's first evaluation round may come right after the switch: the column before it falls
    back to the last training episodes (sampled actions), which the panel says."""
    training = [EpisodeRecord(episode=i, env_steps=50 * i, episode_return=-9.0, phase="dual", sim_time=float(i),
                              wall_time=float(i)) for i in range(1, 11)]
    rounds = [EpisodeRecord(episode=10, env_steps=500, episode_return=-12.0, phase="dual", evaluation=True,
                            evaluation_round=1, evaluation_index=k, sim_time=11.0 + k, wall_time=11.0 + k)
              for k in range(3)]
    [(_, columns)] = clip_episodes.choose_columns(training + rounds, [clip_episodes.Switch("actuator_damage", 500, 10.5)], rows=2)
    assert [c.title for c in columns] == ["before the switch", "right after the switch"]
    assert [r.env_steps for r in columns[0].episodes] == [450, 500] and not columns[0].episodes[0].evaluation
    assert [r.evaluation_index for r in columns[1].episodes] == [0, 1]
    assert "training episode" in clip_render._panel_lines(columns[0], "actuator_damage", columns[0].episodes[0])[-1]


def test_without_a_working_gl_the_report_says_so_in_one_line(bag, tmp_path, monkeypatch):
    monkeypatch.setattr(clip, "GL_BACKENDS", ("no_such_gl",))  # MuJoCo refuses an unknown MUJOCO_GL at import
    result, why_not = clip.write_clip(bag, tmp_path, _switches(bag), rows=ROWS)
    assert result is None and why_not.startswith("no OpenGL for offscreen rendering (no_such_gl: ")
    assert "\n" not in why_not
    _, report, _ = cli.analyze(bag, tmp_path / "report")
    text = report.read_text()
    assert "No clip of the arm: no OpenGL for offscreen rendering" in text and "## Fault switches" in text
