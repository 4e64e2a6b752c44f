"""The policy node's TensorBoard scalars (winflow_ros.control.telemetry.RunTelemetry), written by the real
SummaryWriter and read back as TensorBoard loads them; no ROS (the node hands it its records)."""
import math

from test_benchmark_tensorboard import scalars
from winflow_common.graph import AdaptationRecord, EpisodeRecord, FaultEventRecord
from winflow_ros.control.telemetry import RunTelemetry


def test_the_online_records_become_scalars_against_env_steps(tmp_path):
    board = RunTelemetry(tmp_path)
    board.phase("warmup")
    board.episode(EpisodeRecord(episode=1, env_steps=50, episode_return=-30.0, phase="warmup", buffer_size=50,
                                losses={"flow_loss": None, "retrieval_loss": 0.5, "retrieval_lr": 1e-4}))
    board.phase("dual")
    board.episode(EpisodeRecord(episode=2, env_steps=100, episode_return=-20.0, phase="dual", buffer_size=100,
                                losses={"flow_loss": 2.0, "retrieval_loss": math.nan, "retrieval_lr": 1e-3}))
    for index, ret in enumerate((-6.0, -8.0)):  # one evaluation round: its mean at its end
        board.episode(EpisodeRecord(episode=2, env_steps=100, episode_return=ret, phase="dual", evaluation=True,
                                    evaluation_round=1, evaluation_index=index))
    board.fault_event(FaultEventRecord(fault="actuator_damage", settings={"actuator_damage.scale": 0.25}, sim_time=4.0))
    board.episode(EpisodeRecord(episode=2, env_steps=100, episode_return=-9.0, phase="dual", training=False))
    board.adaptation(AdaptationRecord(kind="change", env_step=150, change_step=120, signal=0.2, baseline=0.05,
                                      statistic=6.0, reacting_until=400))
    board.adaptation(AdaptationRecord(kind="revert", env_step=300, change_step=280, signal=0.04, baseline=0.2,
                                      statistic=5.0, reacting_until=300))
    board.close()
    series = scalars(tmp_path)
    assert series["episode/return"] == [(50, -30.0), (100, -20.0)]  # the act-only episode is left out
    assert series["episode/buffer_size"] == [(50, 50.0), (100, 100.0)]
    assert series["evaluation/return"] == [(100, -6.0), (100, -8.0)]
    assert series["evaluation/round_mean"] == [(100, -7.0)]
    assert series["loss/flow_loss"] == [(100, 2.0)]  # None and NaN are left out
    assert series["loss/retrieval_loss"] == [(50, 0.5)]
    assert [step for step, _ in series["learning_rate/retrieval_lr"]] == [50, 100]
    assert series["phase/index"] == [(0, 1.0), (50, 2.0)]
    assert series["fault/active"] == [(100, 1.0)]  # at the last record's env steps
    assert series["detection/event"] == [(150, 1.0), (300, -1.0)]
