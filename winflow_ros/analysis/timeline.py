"""The bag's one time line and env-step axis: where each record is, which phase, which switch (no ROS).

Episodes, fault events and detections are put on one time line by sim time, which every record
carries (an episode's is that of its last state, a fault event's the sim clock when the sim applied
it): an episode stamped after its end-of-episode training still ends before a switch applied during
that training. A sim that restarts starts its clock anew, so the time line is made of sim runs, one
after the other: a new run begins where the episodes' sim time goes back; a fault event or detection
belongs to the run of the last episode published before it (its `wall_time`), or to the next run
when its sim time is more than RUN_LAG s below that episode's (the sim restarted and the fault was
applied again before the new run's first episode ended). Bags whose episodes lack sim times (older
ones) fall back to wall-clock time (a record's `wall_time`, else the bag's receive time). A fault's
env step is the env steps of the last training episode that ended at or before the switch.

Restarts: a policy that restarts (fresh, or resumed from a checkpoint older than its last episode)
sends counters that go back. The env-step axis stays monotone: the restarted agent's steps continue
from where the bag's last episode before the restart ended (monotone_steps).
"""
from __future__ import annotations

import bisect
import dataclasses

import numpy as np

from winflow_ros.analysis.records import Detection, Episode, FaultEvent, Restart
from winflow_ros.env import task

RUN_LAG = 0.5  # s of sim time a fault event may lag the episode published before it (the injector's clock)


def place_on_timeline(records: list[Episode | FaultEvent | Detection]) -> tuple[list[float], str]:
    """Places on one monotone time line for records in the bag's order, and what orders them.

    "sim time" when every episode carries one (the module docstring says how sim runs are chained),
    else "wall time". A fault event or detection without a sim time (an older policy) takes the place
    of the last episode published by its wall time (a detection: within 1 s after it, as it is
    published just before its episode).
    """
    episodes = [r for r in records if isinstance(r, Episode)]
    if not episodes or any(e.sim_time is None for e in episodes):
        return [r.time for r in records], "wall time"
    run_of: dict[int, int] = {}
    runs, previous = 0, None
    for episode in episodes:  # one publisher: the bag's order is its order
        if previous is not None and episode.sim_time < previous - 1e-9:
            runs += 1
        run_of[id(episode)], previous = runs, episode.sim_time
    by_wall = sorted(episodes, key=lambda e: e.time)
    walls = [e.time for e in by_wall]
    placed: list[tuple[int, float | None, Episode | None]] = []  # (run, sim time, episode it follows)
    for record in records:
        if isinstance(record, Episode):
            placed.append((run_of[id(record)], record.sim_time, record))
            continue
        slack = 1.0 if isinstance(record, Detection) and record.sim_time is None else 0.0
        index = bisect.bisect_right(walls, record.time + slack) - 1
        anchor = by_wall[index] if index >= 0 else None
        run = run_of[id(anchor)] if anchor is not None else 0
        if (record.sim_time is not None and anchor is not None and run < runs
                and record.sim_time < anchor.sim_time - RUN_LAG):
            run += 1
        placed.append((run, record.sim_time, None if record.sim_time is not None else anchor))
    ends = [0.0] * (runs + 1)
    for run, sim_time, _ in placed:
        if sim_time is not None:
            ends[run] = max(ends[run], sim_time)
    offsets = [0.0]
    for end in ends[:-1]:
        offsets.append(offsets[-1] + end + 1.0)
    # Rounded to the microsecond: the policy's stamp * 1e-9 (20.400000000000002) and the injector's
    # sec + nanosec * 1e-9 (20.4) of one sim instant must compare equal.
    return [round(offsets[run] + (sim_time if sim_time is not None
                                  else anchor.sim_time if anchor is not None else 0.0), 6)
            for run, sim_time, anchor in placed], "sim time"


def bag_steps(agent_steps: int, position: float, episodes: list[Episode]) -> int:
    """A detection's agent env-step count on the bag's monotone axis: that of the last episode with that
    count at or before its place on the time line (restarts shift the axis), else the count itself."""
    matches = [e.env_steps for e in episodes if e.agent_env_steps == agent_steps and e.position <= position]
    return matches[-1] if matches else agent_steps


def monotone_steps(episodes: list[Episode]) -> tuple[list[Episode], list[Restart]]:
    """Episodes (time order) on a monotone env-step axis, and the restarts where their counters went back.

    After a restart the agent's counter c maps to c + offset, the offset chosen so that the restarted
    agent's start (c minus the first episode's own steps, 0 for an evaluation or act-only one) falls
    where the last episode before the restart ended.
    """
    placed: list[Episode] = []
    restarts: list[Restart] = []
    offset, last_counter, last_training_counter = 0, None, None
    for episode in episodes:
        counter = episode.env_steps
        trains = episode.training and not episode.evaluation
        # A training episode always adds steps: one that does not (a kill right after the checkpoint's
        # next episode) is the restarted agent's first.
        went_back = last_counter is not None and counter < last_counter
        repeated = trains and last_training_counter is not None and counter <= last_training_counter
        if went_back or repeated:
            own_steps = task.EPISODE_STEPS if trains else 0
            start = placed[-1].env_steps
            offset = start - (counter - own_steps)
            restarts.append(Restart(time=episode.time, env_steps=start, from_agent_steps=last_counter,
                                    to_agent_steps=counter - own_steps))
        last_counter = counter
        if trains:
            last_training_counter = counter
        placed.append(dataclasses.replace(episode, env_steps=counter + offset, agent_env_steps=counter))
    return placed, restarts


def fault_switches(events: list[FaultEvent]) -> list[FaultEvent]:
    """Events that change the fault (name or settings); the arm starts with no fault."""
    switches, current = [], ("none", {})
    for event in events:
        state = (event.fault, event.settings if event.fault != "none" else {})
        if state != current:
            switches.append(event)
            current = state
    return switches


def env_steps_at(position: float, episodes: list[Episode]) -> int:
    """The fault step of a switch at a place on the time line: env steps of the last training episode that
    ended by then (before the first: where the first began, 0 unless the bag starts with a resumed agent)."""
    return max((e.env_steps for e in episodes if e.position <= position), default=first_step(episodes))


def first_step(episodes: list[Episode]) -> int:
    """Env steps where the bag's first training episode began: 0, or a resumed agent's count before it."""
    return max(0, episodes[0].env_steps - task.EPISODE_STEPS) if episodes else 0


def phase_spans(episodes: list[Episode]) -> list[tuple[str, int, int]]:
    """(phase, first env step, last env step) for each run of consecutive episodes in one phase; the first
    begins where the bag's first episode began (a bag of a resumed agent does not begin at 0)."""
    spans: list[tuple[str, int, int]] = []
    start = first_step(episodes)
    for i, episode in enumerate(episodes):
        if i + 1 == len(episodes) or episodes[i + 1].phase != episode.phase:
            spans.append((episode.phase, start, episode.env_steps))
            start = episode.env_steps
    return spans


def evaluation_rounds(evaluation: list[Episode]) -> list[Episode]:
    """One point per evaluation round (the policy node's fixed-target rounds): the mean return of its
    episodes at the round's env step, its std as the spread; [] when the episodes carry no round."""
    rounds: dict[tuple[int, int], list[Episode]] = {}
    for episode in evaluation:
        if episode.evaluation_round is not None:
            rounds.setdefault((episode.env_steps, episode.evaluation_round), []).append(episode)
    return [dataclasses.replace(members[-1], ret=float(np.mean([e.ret for e in members])),
                                spread=float(np.std([e.ret for e in members])))
            for members in sorted(rounds.values(), key=lambda members: members[-1].position)]
