"""ChangeDetector: a two-sided CUSUM on a per-episode learning signal, for faults and repairs of the arm.

Why G's error: G is trained to retrieve the parent state from a child state and an action, an
inverse model of the arm. Its error on the episode just played, before G trains on it, is a held-out
measure of how well that model still fits. When actuators weaken or a joint stops earlier the
mapping changes and the error jumps at once; when the arm is repaired it falls back (or, after G
has re-learnt the broken arm, jumps again). Both directions are changes to react to.

The test (Page, 1954, in its two-sided CUSUM form) runs on x = log(signal): the per-episode error is
heavy-tailed (intact median 0.0064, 90th percentile 0.032), and in log space its spread is about the
same at every level, so one threshold in units of the spread fits before and after a change.
- Baseline: the median of the log values of a window of `window` episodes that ends `gap` episodes
  before the newest, and 1.4826 x their median absolute deviation as the spread (a robust standard
  deviation: the signal is right-skewed, and a reduced joint range shows only in the episodes that
  reach the new limit, so a mean and a mean deviation would be pulled up by the tail and hide them).
  The window moves with the signal, so the slow drift of normal learning (G's error falls as it
  learns, rises when the policy visits new states) moves the baseline, not the statistic; the gap
  keeps a change out of the baseline while its statistic accumulates (a median ignores a minority of
  changed episodes, so a change has about gap + window / 2 episodes to be declared).
- Statistics: z = (x - centre) / spread, clipped to +-`z_clip` (one outlier episode adds at most
  z_clip - drift); S_up = max(0, S_up + z - drift), S_down = max(0, S_down - z - drift).
- A detection when a statistic passes `threshold`: it reports its env step, the direction and the
  estimated change point (the env step where that statistic last left zero, Page's estimate), then
  the detector re-arms: statistics zeroed, and the baseline filled again from the next
  window + gap episodes (no test meanwhile).
Pure Python, no ROS, no torch; tested on recorded series (test/data/).
"""
from __future__ import annotations

import collections
import math
import statistics
from dataclasses import asdict, dataclass
from typing import Any

_SPREAD_FROM_MEDIAN_AD = 1.4826  # standard deviation / median absolute deviation of a normal
_LOG_FLOOR = 1e-9  # log(signal) of a zero error stays finite


@dataclass(frozen=True)
class DetectorSettings:
    """The CUSUM's constants, in units of the signal's own spread (the WINFlowNetsConfig detector_* fields)."""

    threshold: float = 8.0       # h: a change is declared when a statistic passes it
    drift: float = 1.0           # k: shifts smaller than this (in spreads) never accumulate
    z_clip: float = 3.0          # one episode moves a statistic by at most z_clip - drift
    window: int = 30             # episodes whose median and spread are the baseline
    gap: int = 10                # newest episodes kept out of the baseline: a change has that long to accumulate
    # Floor of the spread (log units): a flat signal is not infinitely sensitive. 0.3 is the smallest spread of
    # an unchanged arm's episodes seen on frozen agents (the local ratio: 0.30-0.42 by seed; G's error 0.6-1.1);
    # the 30-episode window's MAD falls below it by chance late in training (docs/learning.md).
    min_spread: float = 0.3

    def __post_init__(self) -> None:
        for name in ("threshold", "drift", "z_clip", "min_spread"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"detector {name} must be a finite number > 0, got {value!r}")
        if self.z_clip <= self.drift:
            raise ValueError(f"detector z_clip ({self.z_clip}) must exceed drift ({self.drift}), or nothing accumulates")
        for name, low in (("window", 3), ("gap", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"detector {name} must be an int >= {low}, got {value!r}")


@dataclass(frozen=True)
class Detection:
    """One declared change: when (env step of the episode that passed the threshold), which way, since when."""

    env_step: int
    direction: str          # "up" (the signal rose: a fault) or "down" (it fell: a repair, or a fault G fits better)
    change_step: int        # Page's estimate of where the change began (the statistic's last zero)
    statistic: float
    baseline: float         # the signal's baseline level before the change (not logged)
    level: float            # the signal in the episode that passed the threshold
    peak_level: float       # the largest signal of the episodes from the change point to the detection

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class ChangeDetector:
    """One- or two-sided CUSUM against a lagged, robust baseline; update() once per episode, in env-step order.

    direction: "up" (only rises are changes), "down" (only falls) or "both".
    """

    def __init__(self, settings: DetectorSettings = DetectorSettings(), direction: str = "both") -> None:
        if direction not in ("up", "down", "both"):
            raise ValueError(f"detector direction must be 'up', 'down' or 'both', got {direction!r}")
        self.settings = settings
        self.direction = direction
        self._history: collections.deque[float] = collections.deque(maxlen=settings.window + settings.gap)
        self._up = 0.0
        self._down = 0.0
        self._up_start = 0
        self._down_start = 0
        # the largest log signal of the episodes since each statistic last left zero (the excursion tested)
        self._up_peak = -math.inf
        self._down_peak = -math.inf
        self._last_step = 0

    @property
    def armed(self) -> bool:
        """True once the history holds a baseline window and its gap (the statistics run)."""
        return len(self._history) == self._history.maxlen

    @property
    def statistics(self) -> tuple[float, float]:
        """(S_up, S_down), in spreads."""
        return self._up, self._down

    def baseline(self) -> tuple[float, float]:
        """(centre, spread) of log(signal) over the baseline window: its median and 1.4826 x its median
        absolute deviation (at least min_spread)."""
        window = list(self._history)[: self.settings.window]
        if not window:
            return 0.0, self.settings.min_spread
        centre = statistics.median(window)
        spread = statistics.median(abs(value - centre) for value in window) * _SPREAD_FROM_MEDIAN_AD
        return centre, max(spread, self.settings.min_spread)

    def update(self, signal: float, env_step: int) -> Detection | None:
        """Feed one episode's signal (>= 0), ending at env_step; a Detection when a change is declared."""
        if isinstance(signal, bool) or not (isinstance(signal, (int, float)) and math.isfinite(signal) and signal >= 0):
            raise ValueError(f"detector signal must be a finite number >= 0, got {signal!r}")
        if env_step < self._last_step:
            raise ValueError(f"detector env_step went back from {self._last_step} to {env_step}")
        settings = self.settings
        value = math.log(signal + _LOG_FLOOR)
        previous_step, self._last_step = self._last_step, env_step
        if not self.armed:
            self._history.append(value)
            return None
        centre, spread = self.baseline()
        self._history.append(value)
        z = max(-settings.z_clip, min(settings.z_clip, (value - centre) / spread))
        if self.direction != "down":
            if self._up == 0.0:
                self._up_start = previous_step
            self._up = max(0.0, self._up + z - settings.drift)
            self._up_peak = max(self._up_peak, value) if self._up > 0.0 else -math.inf
        if self.direction != "up":
            if self._down == 0.0:
                self._down_start = previous_step
            self._down = max(0.0, self._down - z - settings.drift)
            self._down_peak = max(self._down_peak, value) if self._down > 0.0 else -math.inf
        for direction, statistic, start, peak in (("up", self._up, self._up_start, self._up_peak),
                                                  ("down", self._down, self._down_start, self._down_peak)):
            if statistic > settings.threshold:
                detection = Detection(env_step, direction, start, statistic, math.exp(centre), signal, math.exp(peak))
                self._history.clear()
                self._up = self._down = 0.0
                self._up_peak = self._down_peak = -math.inf
                return detection
        return None

    def state_dict(self) -> dict[str, Any]:
        return {
            "history": list(self._history), "up": self._up, "down": self._down, "up_start": self._up_start,
            "down_start": self._down_start, "up_peak": self._up_peak, "down_peak": self._down_peak,
            "last_step": self._last_step,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._history.clear()
        self._history.extend(float(value) for value in state["history"])
        self._up, self._down = float(state["up"]), float(state["down"])
        self._up_start, self._down_start = int(state["up_start"]), int(state["down_start"])
        # Checkpoints written before the peaks were kept: the running excursion's peak starts again from here.
        self._up_peak = float(state.get("up_peak", -math.inf))
        self._down_peak = float(state.get("down_peak", -math.inf))
        self._last_step = int(state["last_step"])


def replay_changes(series: list[tuple[int, float]], settings: DetectorSettings,
                   min_level: float = 0.0) -> list[Detection]:
    """The rising-error detections the fault monitor's change test gives on a recorded (env step, error) series.

    As FaultMonitor does, each detection re-arms a fresh detector. With `min_level` > 0 a detection
    whose peak level (the largest signal from the change point to the detection) is below it is
    dropped (the detector still re-arms): what the monitor reports with that floor.
    A run's series is its run JSON's `detector_signal` (bench/bench_detector.py replays those).
    """
    if isinstance(min_level, bool) or not (isinstance(min_level, (int, float)) and math.isfinite(min_level)
                                           and min_level >= 0):
        raise ValueError(f"min_level must be a finite number >= 0, got {min_level!r}")
    detector, found = ChangeDetector(settings, "up"), []
    for env_step, error in series:
        detection = detector.update(error, env_step)
        if detection is not None:
            detector = ChangeDetector(settings, "up")
            if detection.peak_level >= min_level:
                found.append(detection)
    return found
