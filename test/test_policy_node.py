"""The policy node in its own process against the real sim node process, over real DDS (small budgets)."""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
from pathlib import Path

import pytest
import yaml

from ros_helpers import node_process, stop_process, wait_until
from winflow_common.graph import call_service
from winflow_ros.nodes import policy_params
from winflow_ros.flownets import RUNTIME_FIELDS, WINFlowNetsAgent, WINFlowNetsConfig
from winflow_ros.nodes.policy_node import CHECKPOINT_FILE, CONFIG_FIELDS

pytestmark = pytest.mark.ros_graph

REPO = Path(__file__).resolve().parents[1]
POLICY_YAML = REPO / "config" / "policy.yaml"
SIM_YAML = REPO / "config" / "sim.yaml"
# Small networks and batches: the node's behaviour is under test here, not learning quality.
FAST = {"warmup_steps": 300, "candidate_actions": 100, "flow_actions": 8, "flow_hidden": 32, "flow_layers": 1,
        "retrieval_hidden": 32, "retrieval_layers": 1, "flow_batch_episodes": 4, "flow_updates_per_episode": 1,
        "retrieval_batch_size": 64, "retrieval_updates_per_episode": 2, "buffer_capacity": 20_000,
        "log_every_episodes": 1, "sim_timeout": 1.0, "eval_every_episodes": 3, "eval_episodes": 2}


def round_pattern(count: int) -> list[bool]:
    """Which of `count` dual-phase episodes are evaluations: 3 training ones, then a round of 2 (FAST)."""
    period = FAST["eval_every_episodes"] + FAST["eval_episodes"]
    return [i % period >= FAST["eval_every_episodes"] for i in range(count)]


def ros_args(params_file: Path, overrides: dict[str, object]) -> list[str]:
    args = ["--ros-args", "--params-file", str(params_file)]
    for name, value in overrides.items():
        args += ["-p", f"{name}:={value}"]
    return args


def policy_parameters() -> dict:
    return yaml.safe_load(POLICY_YAML.read_text())["winflow_policy"]["ros__parameters"]


def test_policy_yaml_holds_the_learning_config_of_winflownets_yaml() -> None:
    """config/policy.yaml and config/winflownets.yaml must never drift apart."""
    assert POLICY_YAML.read_text() == policy_params.render(policy_params.LEARNING_YAML.read_text()), \
        "config/policy.yaml is stale: run python -m winflow_ros.nodes.policy_params"
    parameters = policy_parameters()
    learning = {name: parameters[name] for name in CONFIG_FIELDS}
    assert WINFlowNetsConfig.from_dict(learning) == WINFlowNetsConfig.from_yaml(REPO / "config" / "winflownets.yaml")
    for name, value in learning.items():  # ROS parameter types come from the dataclass defaults
        assert type(value) is type(getattr(WINFlowNetsConfig(), name)), name
    assert RUNTIME_FIELDS < set(CONFIG_FIELDS)


class Probe:
    """The test's own node: watches the policy's topics and calls its services and parameters."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters
        from rclpy.qos import DurabilityPolicy, QoSProfile
        from std_msgs.msg import Float64, Float64MultiArray, String
        from std_srvs.srv import Trigger

        self.rclpy = rclpy
        self.node = rclpy.create_node("policy_test_probe")
        self.episodes: list[dict] = []
        self.returns: list[float] = []
        self.phases: list[str] = []
        self.commands: list[list[float]] = []
        self.diagnostics: list[dict[str, str]] = []
        self.node.create_subscription(String, "learning/episode",
                                      lambda m: self.episodes.append(json.loads(m.data)), 100)
        self.node.create_subscription(Float64, "learning/episode_return", lambda m: self.returns.append(m.data), 100)
        self.node.create_subscription(String, "learning/phase", lambda m: self.phases.append(m.data),
                                      QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.node.create_subscription(Float64MultiArray, "joint_commands", lambda m: self.commands.append(list(m.data)),
                                      100)
        self.node.create_subscription(DiagnosticArray, "diagnostics", self._on_diagnostics, 10)
        self.save = self.node.create_client(Trigger, "/winflow_policy/save_checkpoint")
        self.load = self.node.create_client(Trigger, "/winflow_policy/load_checkpoint")
        self.set_parameters = self.node.create_client(SetParameters, "/winflow_policy/set_parameters")
        self.get_parameters = self.node.create_client(GetParameters, "/winflow_policy/get_parameters")
        self.list_parameters = self.node.create_client(ListParameters, "/winflow_policy/list_parameters")

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith("winflow_policy"):
                self.diagnostics.append({kv.key: kv.value for kv in status.values})

    def spin(self) -> None:
        self.rclpy.spin_once(self.node, timeout_sec=0.05)

    def wait(self, predicate, timeout: float, what: str) -> None:
        wait_until(predicate, timeout, self.spin, what)

    def call(self, client, request, timeout: float = 30.0):
        return call_service(client, request, lambda seconds: self.rclpy.spin_once(self.node, timeout_sec=seconds),
                            timeout)

    def trigger(self, client):
        from std_srvs.srv import Trigger

        return self.call(client, Trigger.Request())

    def set(self, name: str, value):
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return self.call(self.set_parameters, request).results[0]

    def get(self, name: str):
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        return parameter_value_to_python(self.call(self.get_parameters, GetParameters.Request(names=[name])).values[0])

    def parameter_names(self) -> set[str]:
        from rcl_interfaces.srv import ListParameters

        return set(self.call(self.list_parameters, ListParameters.Request()).result.names)

    def close(self) -> None:
        self.node.destroy_node()


@pytest.fixture
def probe():
    import rclpy

    rclpy.init()
    probe = Probe()
    yield probe
    probe.close()
    rclpy.shutdown()


def test_policy_learns_over_ros_saves_loads_and_survives_the_sim_going_away(tmp_path: Path, probe: Probe) -> None:
    checkpoints = tmp_path / "checkpoints"
    sim_args = ros_args(SIM_YAML, {"mode": "lockstep"})
    # The sim starts once this probe hears the policy's per-episode topics (volatile): the short warm-up would
    # otherwise be over before a slow discovery matched them, and its records lost.
    with node_process("winflow_ros.nodes.policy_node", ros_args(POLICY_YAML, {**FAST, "checkpoint_dir": checkpoints}),
                      log_path=tmp_path / "policy.log") as policy:
        probe.wait(lambda: all(probe.node.count_publishers(topic) for topic in
                               ("/learning/episode", "/learning/episode_return")), 60,
                   "the policy's learning/episode and learning/episode_return publishers")
        with node_process("sim_bridge.sim_node", sim_args, log_path=tmp_path / "sim.log") as sim:
            # Warm-up (uniform actions, G trains), then dual training (F acts, F and G train), with a round of
            # two evaluation episodes (argmax of F on fixed targets, not stored, no update) after every third.
            probe.wait(lambda: sum(e["phase"] == "dual" for e in probe.episodes[:-1]) >= 7, 180, "dual-phase episodes")
            assert policy.poll() is None and sim.poll() is None
            warmup = [e for e in probe.episodes if e["phase"] == "warmup"]
            dual = [e for e in probe.episodes if e["phase"] == "dual"]
            assert warmup and warmup[-1]["env_steps"] == FAST["warmup_steps"]
            assert all(e["losses"]["flow_loss"] is None and e["losses"]["retrieval_loss"] > 0 for e in warmup)
            assert not any(e["evaluation"] for e in warmup)  # uniform by design in warm-up: nothing to evaluate
            assert [e["evaluation"] for e in dual] == round_pattern(len(dual))
            training = [e for e in probe.episodes if not e["evaluation"]]
            assert all(e["losses"]["flow_loss"] is not None for e in training if e["phase"] == "dual")
            steps = [e["env_steps"] for e in training]
            assert steps == list(range(steps[0], steps[-1] + 1, 50))  # 50 steps per training episode, none lost
            assert all(e["buffer_size"] == e["env_steps"] for e in probe.episodes)  # one shared buffer
            for before, evaluation, after in zip(probe.episodes, probe.episodes[1:], probe.episodes[2:]):
                if evaluation["evaluation"]:  # neither stored nor counted nor trained on
                    assert (evaluation["buffer_size"], evaluation["env_steps"], evaluation["episode"]) == \
                        (before["buffer_size"], before["env_steps"], before["episode"])
                    assert evaluation["losses"]["flow_loss"] is None and evaluation["losses"]["retrieval_loss"] is None
                    assert after["buffer_size"] == evaluation["buffer_size"] + (0 if after["evaluation"] else 50)
            assert all(-200 < e["return"] < 0 and e["sim_time"] > 0 for e in probe.episodes)
            probe.wait(lambda: len(probe.returns) >= len(training), 10, "episode returns")
            assert probe.returns[-len(training):] == [e["return"] for e in training]  # training returns only
            assert probe.phases[-1] == "dual" and "warmup" in probe.phases
            assert all(len(c) == 2 and all(-1 <= a <= 1 for a in c) for c in probe.commands)
            probe.wait(lambda: probe.diagnostics and probe.diagnostics[-1]["phase"] == "dual", 10, "diagnostics")
            assert probe.diagnostics[-1]["dropped_states"] == "0"
            assert float(probe.diagnostics[-1]["latency_p99_ms"]) > 0

            # Parameters: every learning field and node setting, validated by the config, fixed ones fixed.
            names = probe.parameter_names()
            assert set(policy_parameters()) | {"use_sim_time", "start_type_description_service"} == names
            refused = probe.set("flow_actions", 0)
            assert not refused.successful and "flow_actions" in refused.reason
            assert not probe.set("flow_hidden", 64).successful
            assert not probe.set("mode", "realtime").successful
            refused = probe.set("eval_every_episodes", -1)
            assert not refused.successful and probe.get("eval_every_episodes") == 3
            assert probe.set("flow_actions", 16).successful and probe.get("flow_actions") == 16

            # Save, then a corrupt file is refused and changes nothing, then the real load rewinds the counters.
            saved = probe.trigger(probe.save)
            assert saved.success, saved.message
            saved_steps = int(re.search(r"(\d+) env steps", saved.message).group(1))
            checkpoint = checkpoints / CHECKPOINT_FILE
            good = tmp_path / "good.ckpt"
            shutil.copyfile(checkpoint, good)
            checkpoint.write_bytes(b"not a checkpoint" + checkpoint.read_bytes()[16:200])
            corrupt = probe.trigger(probe.load)
            assert not corrupt.success and "agent unchanged" in corrupt.message, corrupt.message
            probe.wait(lambda: probe.episodes[-1]["env_steps"] >= saved_steps + 100, 60, "training to go on")
            shutil.copyfile(good, checkpoint)
            before_load = len(probe.episodes)
            loaded = probe.trigger(probe.load)
            assert loaded.success and f"{saved_steps} env steps" in loaded.message, loaded.message
            probe.wait(lambda: any(e["env_steps"] == saved_steps + 50 for e in probe.episodes[before_load:]), 60,
                       "the first episode of the loaded agent")

            # Periodic checkpoints, switched on at runtime: a loadable file every 2 trained episodes.
            periodic = tmp_path / "periodic"
            assert probe.set("checkpoint_dir", str(periodic)).successful
            assert probe.set("checkpoint_every_episodes", 2).successful
            probe.wait(lambda: (periodic / CHECKPOINT_FILE).exists(), 60, "a periodic checkpoint")
            assert probe.set("checkpoint_every_episodes", 0).successful
            periodic_agent = WINFlowNetsAgent.load(periodic / CHECKPOINT_FILE)
            assert periodic_agent.episodes % 2 == 0 and periodic_agent.env_steps > saved_steps
            assert periodic_agent.config.flow_actions == 16  # the runtime value set above
            # An empty checkpoint_dir is the default folder, $ROS_HOME/winflow_policy (conftest: a temporary ROS_HOME).
            assert probe.set("checkpoint_dir", "").successful
            default_saved = probe.trigger(probe.save)
            default_file = Path(os.environ["ROS_HOME"]) / "winflow_policy" / CHECKPOINT_FILE
            assert default_saved.success and f"saved {default_file} " in default_saved.message, default_saved.message
            assert WINFlowNetsAgent.load(default_file).env_steps >= periodic_agent.env_steps

            # A command the sim never applied (it was paused) is sent again when the sim re-publishes the state.
            from std_srvs.srv import SetBool

            pause = probe.node.create_client(SetBool, "/reacher_sim/pause")
            assert probe.call(pause, SetBool.Request(data=True)).success
            probe.wait(lambda: int(probe.diagnostics[-1]["resent_commands"]) >= 1, 20, "a re-sent command")
            paused_at = probe.episodes[-1]["env_steps"]
            assert probe.call(pause, SetBool.Request(data=False)).success
            probe.wait(lambda: probe.episodes[-1]["env_steps"] >= paused_at + 100, 60, "training after the pause")

            # The sim goes away: the partial episode is dropped, the buffer kept; it comes back: training goes on.
            assert stop_process(sim) == 0
            probe.wait(lambda: probe.diagnostics[-1]["sim_connected"] == "false", 20, "the policy to miss the sim")
            buffer_while_gone = int(probe.diagnostics[-1]["buffer_size"])
            assert buffer_while_gone > 0
            last_before = probe.episodes[-1]["env_steps"]
            with node_process("sim_bridge.sim_node", sim_args, log_path=tmp_path / "sim_again.log"):
                probe.wait(lambda: probe.episodes[-1]["env_steps"] >= last_before + 100, 60,
                           "training after the sim is back")
            assert probe.episodes[-1]["buffer_size"] > buffer_while_gone
            assert policy.poll() is None
    log = (tmp_path / "policy.log").read_text()
    assert re.search(rf"checkpoint {re.escape(str(periodic / CHECKPOINT_FILE))} \| \d+ episodes, \d+ env steps", log)
    assert "no state from the sim" in log and "sim is back" in log
    assert re.search(r"episode \d+ \| env steps \d+ \| phase dual \| return", log)
    assert re.search(r"evaluation episode after \d+ env steps \| return -?\d", log)


def test_policy_killed_mid_run_resumes_from_its_last_checkpoint(tmp_path: Path, probe: Probe) -> None:
    """SIGKILL (no clean shutdown), then the same command again: the agent goes on from the last periodic checkpoint."""
    checkpoints = tmp_path / "checkpoints"
    checkpoint = checkpoints / CHECKPOINT_FILE
    # A progress line every 3 episodes and an evaluation every 3rd dual one: the progress lines must not
    # fall on the evaluations' turns (6 warm-up episodes, so they would with one count for both).
    policy_args = ros_args(POLICY_YAML, {**FAST, "checkpoint_dir": checkpoints, "checkpoint_every_episodes": 2,
                                         "log_every_episodes": 3})
    with node_process("sim_bridge.sim_node", ros_args(SIM_YAML, {"mode": "lockstep"}), log_path=tmp_path / "sim.log"):
        with node_process("winflow_ros.nodes.policy_node", policy_args, log_path=tmp_path / "policy.log") as policy:
            progress = re.compile(r"episode \d+ \| env steps \d+ \| phase dual \| return")
            probe.wait(lambda: any(e["phase"] == "dual" and e["episode"] >= 9 for e in probe.episodes)
                       and progress.search((tmp_path / "policy.log").read_text()) is not None, 180,
                       "dual-phase training past a few checkpoints, with a progress line")
            os.killpg(policy.pid, signal.SIGKILL)
            assert policy.wait(timeout=10) == -signal.SIGKILL
        saved = WINFlowNetsAgent.load(checkpoint)  # a kill never leaves a torn file (atomic writes)
        assert saved.episodes >= 8 and saved.episodes % 2 == 0 and saved.phase == "dual"
        # Records the killed node published before it died may still be on their way: let them land,
        # then hold the sim until this probe hears the new node, so none of its records is missed.
        from std_srvs.srv import SetBool

        pause = probe.node.create_client(SetBool, "/reacher_sim/pause")
        assert probe.call(pause, SetBool.Request(data=True)).success
        for _ in range(20):
            probe.spin()
        before = len(probe.episodes)
        again_log = tmp_path / "policy_again.log"
        def publishers() -> set[bytes]:  # the killed node's stay in the graph until their lease ends
            return {bytes(info.endpoint_gid) for info in probe.node.get_publishers_info_by_topic("/learning/episode")}

        known = publishers()
        with node_process("winflow_ros.nodes.policy_node", policy_args, log_path=again_log):
            probe.wait(lambda: publishers() - known, 60, "the resumed node's learning/episode publisher")
            for _ in range(20):
                probe.spin()
            assert probe.call(pause, SetBool.Request(data=False)).success
            probe.wait(lambda: any(not e["evaluation"] for e in probe.episodes[before:]), 60,
                       "the resumed agent's first training episode")
            assert probe.set("training", False).successful  # act only: the progress line says so
            probe.wait(lambda: "training is off" in again_log.read_text(), 60, "an act-only progress line")
    first = next(e for e in probe.episodes[before:] if not e["evaluation"])
    assert (first["episode"], first["env_steps"], first["phase"]) == \
        (saved.episodes + 1, saved.env_steps + 50, "dual")
    assert first["buffer_size"] == saved.buffer_size + 50
    assert (f"resumed from {checkpoint}: phase dual, {saved.episodes} episodes, {saved.env_steps} env steps"
            in again_log.read_text())
    assert re.search(r"act-only episode \| return -?[\d.]+ \(argmax of F\) \| training is off: nothing stored or "
                     r"trained, agent at \d+ episodes", again_log.read_text())

    # A checkpoint that cannot be read stops the start (it is never overwritten); resume:=false starts afresh.
    checkpoint.write_bytes(b"not a checkpoint")
    with node_process("winflow_ros.nodes.policy_node", policy_args, log_path=tmp_path / "corrupt.log") as policy:
        assert policy.wait(timeout=60) == 2
    assert f"refusing to start: cannot resume: {checkpoint}" in (tmp_path / "corrupt.log").read_text()
    assert checkpoint.read_bytes() == b"not a checkpoint"
    fresh_args = ros_args(POLICY_YAML, {**FAST, "checkpoint_dir": checkpoints, "resume": False})
    with node_process("winflow_ros.nodes.policy_node", fresh_args, log_path=tmp_path / "fresh.log") as policy:
        wait_until(lambda: "phase warmup" in (tmp_path / "fresh.log").read_text() or policy.poll() is not None, 60,
                   what="the fresh start")
        assert policy.poll() is None


def test_invalid_states_are_dropped_and_counted(tmp_path: Path, probe: Probe) -> None:
    """With no sim, the test publishes the sim's topics itself: a NaN state is never acted on or learned from."""
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import JointState

    joints = probe.node.create_publisher(JointState, "joint_states", 10)
    target = probe.node.create_publisher(PointStamped, "target", 10)
    fingertip = probe.node.create_publisher(PointStamped, "fingertip", 10)

    def publish_state(sec: int, position: list[float], names=("joint0", "joint1")) -> None:
        state = JointState(name=list(names), position=position, velocity=[0.0, 0.0], effort=[0.0, 0.0])
        state.header.stamp.sec = sec
        points = []
        for x in (0.1, 0.2):
            point = PointStamped()
            point.header.stamp.sec = sec
            point.point.x, point.point.z = x, 0.01
            points.append(point)
        joints.publish(state)
        target.publish(points[0])
        fingertip.publish(points[1])

    with node_process("winflow_ros.nodes.policy_node", ros_args(POLICY_YAML, FAST), log_path=tmp_path / "policy.log"):
        probe.wait(lambda: all(p.get_subscription_count() >= 1 for p in (joints, target, fingertip)), 30,
                   "the policy's subscriptions")
        publish_state(1, [math.nan, 0.0])
        publish_state(1, [math.nan, 0.0])  # the sim's heartbeat re-publication: the same state, counted once
        probe.wait(lambda: probe.diagnostics and probe.diagnostics[-1]["dropped_states"] == "1", 20, "the NaN drop")
        assert "finite" in probe.diagnostics[-1]["last_drop_reason"]
        publish_state(2, [0.0, 0.0], names=("joint0", "elbow"))
        probe.wait(lambda: probe.diagnostics[-1]["dropped_states"] == "2", 20, "the malformed-state drop")
        assert "joint1" in probe.diagnostics[-1]["last_drop_reason"]
        assert probe.diagnostics[-1]["env_steps"] == probe.diagnostics[-1]["buffer_size"] == "0"
    assert probe.commands == []
    assert "dropped invalid state" in (tmp_path / "policy.log").read_text()


def test_policy_refuses_bad_start_parameters(tmp_path: Path) -> None:
    with node_process("winflow_ros.nodes.policy_node", ros_args(POLICY_YAML, {"flow_lr": 2.0}),
                      log_path=tmp_path / "policy.log") as policy:
        assert policy.wait(timeout=60) == 2
    assert "refusing to start: flow_lr must be" in (tmp_path / "policy.log").read_text()


def test_realtime_mode_keeps_acting_while_it_trains(tmp_path: Path, probe: Probe) -> None:
    """Realtime sim at 50 Hz: training runs in the policy's own thread while control goes on (latency: bench/)."""
    with node_process("sim_bridge.sim_node", ros_args(SIM_YAML, {"mode": "realtime", "rate_hz": 50.0}),
                      log_path=tmp_path / "sim.log"), \
            node_process("winflow_ros.nodes.policy_node", ros_args(POLICY_YAML, {**FAST, "mode": "realtime",
                                                                           "warmup_steps": 100}),
                         log_path=tmp_path / "policy.log") as policy:
        probe.wait(lambda: sum(e["phase"] == "dual" for e in probe.episodes) >= 3, 90, "dual-phase episodes")
        assert policy.poll() is None
        probe.wait(lambda: probe.diagnostics and probe.diagnostics[-1]["mode"] == "realtime", 10, "diagnostics")
        assert int(probe.diagnostics[-1]["latency_samples"]) > 200
    dual = [e for e in probe.episodes if e["phase"] == "dual"]
    assert [e["evaluation"] for e in dual] == round_pattern(len(dual))
    training = [e for e in probe.episodes if not e["evaluation"]]
    assert all(e["losses"]["flow_loss"] is not None for e in training if e["phase"] == "dual")
    steps = [e["env_steps"] for e in training]
    assert steps == list(range(steps[0], steps[-1] + 1, 50))
