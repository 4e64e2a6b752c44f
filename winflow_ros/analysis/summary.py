"""The figures of a run's report, computed from its RunLog: phases, each fault switch, final performance (no ROS).

Recovery after a fault switch (docs/policy.md): with W = `window` episodes, the arm has recovered at
the first post-switch episode from which on every mean of W consecutive post-switch returns stays at
or above the threshold R - tolerance * (R - Z) (R - tolerance * |R| when R is at or below the
zero-torque level Z, task.ZERO_TORQUE_RETURN): metrics.steps_to_recover, the benchmark's definition.
R, the reference level, is metrics.recovery_reference: what a fresh learner reaches on that broken
arm after a switch into a fault, the level before the first fault after a repair. Steps to recover =
env steps at the end of that episode minus env steps at the switch; 'not recovered' if that never
happens before the next switch or the end of the bag. An episode counts as post-switch if it ended
after the switch.

Detections: the report gives each switch's detection delay (env steps from the switch to the first
detection after it) and counts detections before the first switch as false alarms.

Series: the policy node runs an evaluation episode (argmax of F, not stored or trained on,
`"evaluation": true`) every `eval_every_episodes` dual-phase episodes; training episodes sample
actions in proportion to exp F and so sit near the random-policy level. The before/after figures,
the recovery and the final performance use the evaluation episodes when the bag has any (one point
per fixed-target round when the episodes carry rounds), else the training episodes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from winflow_ros.analysis import metrics
from winflow_ros.analysis.records import FaultEvent, RunLog
from winflow_ros.analysis.timeline import env_steps_at, evaluation_rounds, fault_switches, phase_spans
from winflow_ros.env import task


@dataclass(frozen=True)
class FaultReport:
    """Performance around one fault switch (returns are dense Reacher returns)."""

    event: FaultEvent
    env_steps: int
    pre_mean: float | None
    pre_std: float | None
    pre_count: int
    post_first_mean: float | None
    post_first_count: int
    segment_last_mean: float | None
    segment_last_count: int
    post_count: int
    reference: float | None  # the level recovery is measured against (fresh learner on this fault, or pre-fault)
    reference_kind: str | None  # "fresh learner" (a fault), "pre-fault" (a repair) or None (no level known)
    threshold: float | None  # the return the post-switch moving average must reach and keep to count as recovered
    steps_to_recover: int | None
    detection_step: int | None = None  # the policy's first detection after the switch (env steps), if any
    detection_delay: int | None = None


@dataclass(frozen=True)
class Summary:
    """Everything the report states, computed from a RunLog."""

    phases: list[tuple[str, int, int]]
    faults: list[FaultReport]
    final_mean: float
    final_std: float
    final_count: int
    window: int
    tolerance: float
    series: str  # "evaluation" or "training": the episodes the figures are computed from
    false_alarms: int = 0  # detections before the first fault switch
    unit: str = "episodes"  # what window and final_count count: "episodes", or "rounds" (evaluation rounds' means)
    training_window: int = 10  # episodes of the training returns' moving average (the window asked for)


def summarize(run: RunLog, window: int = 10, tolerance: float = 0.1, final_episodes: int = 20,
              reference_levels: dict[str, float] | None = None) -> Summary:
    """Phases, per-fault before/after/recovery/detection figures and final performance of a run.

    The figures come from the evaluation episodes when the run has any, else from the training ones.
    Recovery after a switch into a fault is measured against the fault's fresh-learner level
    (reference_levels, default metrics.FRESH_LEARNER_LEVELS), after a repair (a switch
    to none) against the pre-fault level of the first switch; a fault without a known level has none.
    """
    if window < 1 or final_episodes < 1 or not tolerance >= 0:
        raise ValueError(f"window ({window}) and final_episodes ({final_episodes}) must be >= 1, "
                         f"tolerance ({tolerance}) >= 0")
    training = run.training_episodes
    series = "evaluation" if run.evaluation_episodes else "training"
    episodes = run.evaluation_episodes or training
    rounds, unit, training_window = evaluation_rounds(run.evaluation_episodes), "episodes", window
    if rounds:  # fixed-target rounds: each round's mean is one point, window and final count rounds
        size = max(1, round(len(run.evaluation_episodes) / len(rounds)))
        episodes, unit = rounds, "rounds"
        window, final_episodes = max(1, math.ceil(window / size)), max(1, math.ceil(final_episodes / size))
    times = np.array([e.position for e in episodes])  # places on the bag's one time line
    returns = np.array([e.ret for e in episodes])
    switches = fault_switches(run.fault_events)
    detection_steps = [d.env_steps for d in run.detections]
    reports = []
    intact_level: float | None = None  # the level before the first switch: a repair's reference
    for k, event in enumerate(switches):
        segment_start = switches[k - 1].position if k else -math.inf
        segment_end = switches[k + 1].position if k + 1 < len(switches) else math.inf
        pre = returns[(times > segment_start) & (times <= event.position)][-window:]
        post_mask = (times > event.position) & (times <= segment_end)
        post, post_steps = returns[post_mask], np.array([e.env_steps for e in episodes])[post_mask]
        switch_steps = env_steps_at(event.position, training)
        pre_mean = float(pre.mean()) if len(pre) else None
        if k == 0:
            intact_level = pre_mean
        reference, reference_kind = metrics.recovery_reference(event.fault, intact_level, reference_levels)
        threshold = None if reference is None else metrics.recovery_threshold(reference, task.ZERO_TORQUE_RETURN, tolerance)
        steps_to_recover = None
        if threshold is not None:
            recovered_at = metrics.steps_to_recover(post_steps, post, threshold, window)
            steps_to_recover = None if recovered_at is None else recovered_at - switch_steps
        next_steps = env_steps_at(segment_end, training) if k + 1 < len(switches) else math.inf
        detection_step = metrics.first_detection(detection_steps, switch_steps, next_steps)
        reports.append(FaultReport(
            event=event, env_steps=switch_steps, pre_mean=pre_mean,
            pre_std=float(pre.std()) if len(pre) else None, pre_count=len(pre),
            post_first_mean=float(post[:window].mean()) if len(post) else None,
            post_first_count=len(post[:window]),
            segment_last_mean=float(post[-window:].mean()) if len(post) else None,
            segment_last_count=len(post[-window:]),
            post_count=len(post), reference=reference, reference_kind=reference_kind, threshold=threshold,
            steps_to_recover=steps_to_recover,
            detection_step=detection_step,
            detection_delay=None if detection_step is None else detection_step - switch_steps))
    if series == "training":  # warm-up and pretrain act uniformly: no final figure of the learned policy
        trained = returns[[e.phase == "dual" for e in episodes]]
        returns = trained if len(trained) else returns
    final = metrics.final_performance(returns, final_episodes)
    first_switch = reports[0].env_steps if reports else math.inf
    return Summary(phases=phase_spans(training), faults=reports, final_mean=final.mean,
                   final_std=final.std, final_count=final.n, window=window, tolerance=tolerance,
                   series=series, false_alarms=metrics.false_alarms(detection_steps, first_switch),
                   unit=unit, training_window=training_window)


def fault_label(event: FaultEvent) -> str:
    """`actuator_damage (scale=0.25, actuators=[0, 1])`: the settings under their short names."""
    settings = ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in event.settings.items())
    return event.fault + (f" ({settings})" if settings and event.fault != "none" else "")


def _mean_or_none(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def summary_record(run: RunLog, summary: Summary) -> dict:
    """The machine-readable summary (summary.json): the first fault's figures, final performance, sampled returns.

    Greedy figures come from summary.series (evaluation episodes when the bag has any); the sampled
    ones from the training episodes (actions drawn from F): the last metrics.SAMPLED_EPISODES before the first
    switch and at the end. Keys with no data are null.
    """
    first = summary.faults[0] if summary.faults else None
    training = run.training_episodes
    before = [e.ret for e in training if first is None or e.position <= first.event.position][-metrics.SAMPLED_EPISODES:]
    return {
        "series": summary.series,
        "steps": max((e.env_steps for e in run.episodes), default=0),
        "fault": first.event.fault if first else None,
        "fault_step": first.env_steps if first else None,
        "pre_fault_return": first.pre_mean if first else None,
        "post_fault_return": first.segment_last_mean if first else None,
        "post_fault_first_return": first.post_first_mean if first else None,
        "steps_to_recover": first.steps_to_recover if first else None,
        "recovery_threshold": first.threshold if first else None,
        "recovery_reference": first.reference if first else None,
        "detection_step": first.detection_step if first else None,
        "detection_delay": first.detection_delay if first else None,
        "false_alarms": summary.false_alarms,
        "detections": [{"kind": d.kind, "env_step": d.env_steps, "changed_share": d.changed_share,
                        "flow_reset": d.flow_reset, "authority": d.authority}
                       for d in run.detections],
        "final_performance": summary.final_mean,
        "final_performance_std": summary.final_std,
        "pre_fault_sampled_return": _mean_or_none(before) if first else None,
        "final_sampled_return": _mean_or_none([e.ret for e in training[-metrics.SAMPLED_EPISODES:]]),
        "window": summary.window,
        "act_only_episodes": len(run.act_only_episodes),
        "restarts": len(run.restarts),
    }
