"""The actuators' authority: how far an action moves the arm in one step, against how far it moved the arm before.

A linear least-squares fit of the state change s' - s on (a, s, 1) over a stretch of transitions gives
the action's effect, one row per action dimension (the fit's state terms take up the arm's own
motion and the policy's dependence on the state, so the rows are what the action alone does).
Weakened actuators scale those rows (a torque scale of 0.25 reads 0.25 after 250 steps); a joint
stopped early leaves them nearly as they were (0.87-0.93 under reduced ROM, 1.00 on the intact arm:
docs/learning.md, "Under damage the horizon is short"). The monitor measures it at each change
detection and sets F's discount from it (FaultMonitor.discount).
"""
from __future__ import annotations

import numpy as np

from winflow_ros.flownets.buffer import EpisodeReplayBuffer

NOMINAL_WINDOW = 5000  # transitions before the first change point that the intact arm's fit uses
MIN_FIT_ROWS = 4  # a fit needs at least this many transitions per fitted coefficient
AUTHORITY_RANGE = (0.01, 1.0)  # the ratio is clipped to this: no horizon shorter than the tuned one, none endless


def action_effect(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray | None:
    """(action size, observation size): the fitted change of each observation value per unit of each action
    value; None where there are too few transitions for the fit."""
    inputs = np.concatenate([action, obs, np.ones((len(obs), 1))], axis=1).astype(np.float64)
    if len(inputs) < MIN_FIT_ROWS * inputs.shape[1]:
        return None
    coefficients, *_ = np.linalg.lstsq(inputs, (next_obs - obs).astype(np.float64), rcond=None)
    return coefficients[: action.shape[1]]


def authority(effect: np.ndarray, nominal: np.ndarray) -> float:
    """How much of the nominal effect the arm has now: the projection of effect on nominal over nominal's
    squared norm (1: unchanged, 0.25: a quarter of the torque), clipped to AUTHORITY_RANGE."""
    ratio = float((effect * nominal).sum() / max(float((nominal * nominal).sum()), 1e-12))
    return min(max(ratio, AUTHORITY_RANGE[0]), AUTHORITY_RANGE[1])


def window_effect(buffer: EpisodeReplayBuffer, newest: int, count: int) -> np.ndarray | None:
    """The action's effect fitted on count transitions ending `newest` transitions before the newest one
    (newest 0: the newest count); None where the buffer holds too few of them for the fit."""
    count = min(count, buffer.size - newest)
    if count < 1:
        return None
    obs, action, next_obs = buffer.last_transitions(newest + count)
    return action_effect(obs[:count], action[:count], next_obs[:count])
