"""The graph's records: one JSON round trip for what the policy and the injector write and the readers parse."""
import json
import math

import pytest

from winflow_common.graph import NODES, TOPICS, EpisodeRecord, FaultEventRecord, RecordError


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


def test_node_and_topic_names_are_unique():
    assert len({node.name for node in NODES}) == len(NODES) and len({topic.name for topic in TOPICS}) == len(TOPICS)
