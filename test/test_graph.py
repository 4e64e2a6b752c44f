"""The graph's records: one JSON round trip for what the policy and the injector write and the readers parse."""
import json
import math

import pytest

from winflow_common.graph import NODES, TOPICS, AdaptationRecord, EpisodeRecord, FaultEventRecord, RecordError


def test_an_episode_record_round_trips_through_its_json():
    record = EpisodeRecord(episode=7, env_steps=350, episode_return=-12.5, phase="dual", evaluation=True,
                           training=True, losses={"flow_loss": 0.25, "retrieval_loss": None}, buffer_size=300,
                           sim_time=7.02, wall_time=1700000000.0)
    text = record.to_json()
    assert json.loads(text)["return"] == -12.5 and "pretrain_env_steps" not in json.loads(text)
    assert EpisodeRecord.from_json(text) == record


def test_an_episode_record_from_an_older_bag_gets_defaults():
    record = EpisodeRecord.from_json('{"env_steps": 50, "return": -40.0}')
    assert (record.phase, record.evaluation, record.training, record.buffer_size) == ("unknown", False, True, None)
    assert math.isnan(record.wall_time) and record.episode == -1


@pytest.mark.parametrize("text", ['not json', '[1, 2]', '{"env_steps": 50}', '{"env_steps": 50, "return": NaN}',
                                  '{"env_steps": "50", "return": -1.0}'])
def test_a_malformed_episode_record_is_refused(text):
    with pytest.raises(RecordError):
        EpisodeRecord.from_json(text)


def test_a_fault_event_round_trips_and_needs_a_fault_name():
    event = FaultEventRecord(fault="actuator_damage", settings={"actuator_damage.scale": 0.25}, sim_time=30.0,
                             sim_step=1500, wall_time=1.0, source="schedule step=1500:actuator_damage",
                             sim_parameters={"actuator_scale": [0.25, 0.25]})
    assert FaultEventRecord.from_json(event.to_json()) == event
    with pytest.raises(RecordError, match="fault name"):
        FaultEventRecord.from_json('{"settings": {}}')


def test_an_evaluation_round_episode_keeps_its_round_and_index():
    record = EpisodeRecord(episode=7, env_steps=350, episode_return=-8.0, phase="dual", evaluation=True,
                           evaluation_round=3, evaluation_index=4, wall_time=1.0)
    assert EpisodeRecord.from_json(record.to_json()) == record
    assert "evaluation_round" not in json.loads(EpisodeRecord(1, 50, -9.0, "dual").to_json())


def test_an_adaptation_record_round_trips_and_needs_a_kind_and_a_step():
    record = AdaptationRecord(kind="change", env_step=15250, change_step=15000, signal=0.047, baseline=0.0021,
                              statistic=8.6, reacting_until=20250, changed_share=0.9, flow_reset="last", authority=0.25,
                              sim_time=318.5, wall_time=2.0)
    assert AdaptationRecord.from_json(record.to_json()) == record
    for text in ('{"env_step": 5}', '{"kind": "change"}', '{"kind": "change", "env_step": "5"}', "[]"):
        with pytest.raises(RecordError):
            AdaptationRecord.from_json(text)
    older = AdaptationRecord.from_json('{"kind": "revert", "env_step": 900}')
    assert (older.change_step, older.reacting_until, older.sim_time) == (900, 900, None)
    assert math.isnan(older.signal) and math.isnan(older.changed_share) and older.flow_reset == "none"
    assert math.isnan(older.authority)


def test_node_and_topic_names_are_unique():
    assert len({node.name for node in NODES}) == len(NODES) and len({topic.name for topic in TOPICS}) == len(TOPICS)


@pytest.mark.ros_graph
def test_an_idempotent_call_is_sent_again_until_the_server_answers():
    """A request the server does not answer in time is withdrawn and sent again (resend_every); without it
    the one request waits. Here the server does not spin for its first 1.5 s, as a busy or late-matched one."""
    import time

    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_srvs.srv import SetBool

    from ros_helpers import ros_node
    from winflow_common.graph import call_service

    with ros_node("caller") as caller:
        server = Node("slow_server", context=caller.context)
        requests = []

        def answer(request, response):
            requests.append(request.data)
            response.success = True
            return response

        server.create_service(SetBool, "slow_pause", answer)
        client = caller.create_client(SetBool, "slow_pause")
        caller_executor = SingleThreadedExecutor(context=caller.context)
        server_executor = SingleThreadedExecutor(context=caller.context)
        caller_executor.add_node(caller)
        server_executor.add_node(server)
        server_starts = time.monotonic() + 1.5

        def spin(seconds: float) -> None:
            caller_executor.spin_once(timeout_sec=seconds)
            if time.monotonic() > server_starts:
                server_executor.spin_once(timeout_sec=0.0)

        try:
            assert call_service(client, SetBool.Request(data=True), spin, timeout=10.0, resend_every=0.5).success
            assert len(requests) >= 2, "the withdrawn requests reach the server too: it was asked again"
        finally:
            server.destroy_node()
