"""The lockstep protocol with the sim: states from messages, the reset handshake, silence, re-sends.

The sim publishes the three messages of a state with one stamp after every step and after a reset,
then waits for one command. SimLink turns messages into States, remembers the command that answers
the last state (a re-published state means the command got lost: send it again), keeps the reset in
flight and the stamp of the state its answer names, and notices a silent sim. It knows nothing of
episodes or learning: OnlineLoop decides what a state means. Executor thread only.
"""
from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from winflow_common.graph import FINGERTIP, JOINT_STATES, TARGET
from winflow_ros.control.ports import ControlPorts, OnlineSettings
from winflow_ros.env import task

STATE_PARTS = (JOINT_STATES.name, TARGET.name, FINGERTIP.name)  # the messages of one state, by topic
LATENCY_WINDOW = 2000  # control latencies kept for the diagnostics percentiles
RESET_TIME_WINDOW = 100  # reset request -> first command of the episode, kept for the diagnostics
MAX_PENDING_STAMPS = 16  # incomplete states kept while their other parts are on the way
# A re-published state (same stamp) after this long means the sim did not get our command (lost,
# or the sim was paused): send it again. The sim re-publishes only after republish_period (0.5 s)
# without publishing, so a command merely on its way is never doubled.
RESEND_AFTER = 0.25  # s (wall)
LOST_LOG_PERIOD = 10.0  # s (wall) between two "still waiting for the sim" lines
WARNING_PERIOD = 5.0  # s (wall) between two repeats of a warning that can come at every step


@dataclass(frozen=True)
class State:
    """One control step's state: observation, the points the reward needs, when it was complete."""

    stamp: int
    obs: np.ndarray
    fingertip: np.ndarray
    target: np.ndarray
    received: float  # clock() when its last part arrived


class InvalidState(ValueError):
    """A complete state the task refuses; SimLink has counted it and warned."""


def stamp_ns(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class SimLink:
    """One command per new state, one reset at a time, and the sim's silence noticed."""

    def __init__(self, settings: OnlineSettings, ports: ControlPorts, clock: Callable[[], float],
                 buffer_size: Callable[[], int]) -> None:
        self.settings = settings
        self._ports = ports
        self._clock = clock
        self._buffer_size = buffer_size  # for the log lines: what a silent sim does not cost
        self._parts: dict[int, dict[str, Any]] = {}
        self._last_stamp: int | None = None
        self.latest: State | None = None  # the last valid complete state
        self._last_heard: float | None = None
        self.sim_lost = False
        self._lost_logged_at = -math.inf
        self._warned_at: dict[str, float] = {}
        self.reset_pending = False
        self._reset_requested_at = 0.0
        self._reset_stamp: int | None = None  # stamp of the state the last completed reset published
        self._waiting_since = clock()
        self._command: tuple[int, np.ndarray] | None = None  # (stamp answered, action) while an episode runs
        self._last_command_at = -math.inf
        self.dropped_states = 0
        self.last_drop_reason = ""
        self.resent_commands = 0
        self.latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.reset_times: deque[float] = deque(maxlen=RESET_TIME_WINDOW)

    @property
    def sim_heard(self) -> bool:
        return self._last_heard is not None and not self.sim_lost

    @property
    def reset_answered(self) -> bool:
        """The last reset's answer named its state, which no episode has started from yet."""
        return self._reset_stamp is not None

    # ---- states and commands ----------------------------------------------------------------

    def receive(self, part: str, msg: Any) -> State | None:
        """Collect the three messages of one stamp: the State of a complete new stamp, else None.

        Raises InvalidState for a complete state the task refuses (counted, warned about).
        """
        now = self._clock()
        stamp = stamp_ns(msg)
        self._last_heard = now
        if self.sim_lost:
            self.sim_lost = False
            self._ports.log("info", f"sim is back (buffer kept: {self._buffer_size()} transitions)"
                            if self._last_stamp is not None else "sim found")
        if stamp == self._last_stamp:
            self._on_republished(stamp, now)
            return None
        parts = self._parts.setdefault(stamp, {})
        parts[part] = msg
        if len(parts) < len(STATE_PARTS):
            while len(self._parts) > MAX_PENDING_STAMPS:
                del self._parts[min(self._parts)]
            return None
        self._parts = {s: p for s, p in self._parts.items() if s > stamp}
        self._last_stamp = stamp
        try:
            obs = task.observation_from_messages(parts["joint_states"], parts["target"], parts["fingertip"])
        except ValueError as error:
            self.dropped_states += 1
            self.last_drop_reason = str(error)
            self._warn_throttled("invalid", f"dropped invalid state ({error}); {self.dropped_states} dropped so far")
            raise InvalidState(str(error)) from None
        self.latest = State(stamp, obs, _point(parts["fingertip"]), _point(parts["target"]), now)
        return self.latest

    def send(self, state: State, action: np.ndarray) -> None:
        """Answer `state` with `action` (kept for a re-send until the episode ends)."""
        self._command = (state.stamp, action)
        self._transmit(action)
        self.latencies.append(self._last_command_at - state.received)

    def _transmit(self, action: np.ndarray) -> None:
        self._ports.send_command(action)
        self._last_command_at = self._clock()

    def _on_republished(self, stamp: int, now: float) -> None:
        """The sim's heartbeat re-published a state already handled: re-send its command if it got lost."""
        if self._command is None or self._command[0] != stamp:
            return
        if now - self._last_command_at < RESEND_AFTER:
            return
        self.resent_commands += 1
        self._warn_throttled("resend", f"the sim re-published a state it has our command for; sending it again "
                             f"({self.resent_commands} so far)")
        self._transmit(self._command[1])

    def _warn_throttled(self, kind: str, message: str) -> None:
        """A warning of a kind that may come at every control step: at most one per WARNING_PERIOD."""
        now = self._clock()
        if now - self._warned_at.get(kind, -math.inf) >= WARNING_PERIOD:
            self._warned_at[kind] = now
            self._ports.log("warning", message)

    # ---- between episodes: resets -------------------------------------------------------------

    def idle(self) -> None:
        """No episode runs from now on: nothing to re-send, and silence counts from now."""
        self._command = None
        self._waiting_since = self._clock()

    def restart(self) -> None:
        """The episode in progress (if any) is dropped: the next one needs a new reset."""
        self._reset_stamp = None
        self.idle()

    def heard_now(self) -> None:
        """Lockstep training just held the sim up: that is not the sim being silent."""
        self._waiting_since = self._last_heard = self._clock()

    def request_reset(self, seed: int | None) -> bool:
        """Ask for a reset (seeded when seed is not None); False if the sim's service is not there."""
        if not self._ports.request_reset(seed):
            return False
        self.reset_pending = True
        self._reset_requested_at = self._clock()
        return True

    def reset_done(self, success: bool, message: str) -> bool:
        """The answer to the reset in flight; True when it names the stamp of the state the reset published."""
        self.reset_pending = False
        if not success:
            self._ports.log("warning", f"reset refused: {message}")
            return False
        try:
            stamp = json.loads(message)["stamp"]
            self._reset_stamp = int(stamp["sec"]) * 1_000_000_000 + int(stamp["nanosec"])
        except (ValueError, KeyError, TypeError) as error:
            self._ports.log("error", f"reset answer without a state stamp ({error!r}): {message!r}")
            return False
        return True

    def take_reset_state(self, state: State | None) -> bool:
        """True (once) when `state` is the answered reset's state or a later one: an episode starts from it."""
        if state is None or state.stamp < self._reset_stamp:
            return False
        self._reset_stamp = None
        return True

    def record_reset_time(self) -> None:
        """The episode's first command just went out: how long its reset took, for the diagnostics."""
        self.reset_times.append(self._last_command_at - self._reset_requested_at)

    def abandon_reset(self) -> None:
        if self.reset_pending:
            self._ports.abandon_reset()
            self.reset_pending = False
        self._reset_stamp = None
        self._waiting_since = self._clock()

    # ---- the watchdog's checks --------------------------------------------------------------

    def silence(self, now: float) -> str | None:
        """None while the sim is heard; "lost" when it has just been silent for sim_timeout, "silent" after.

        Logs the loss, and every LOST_LOG_PERIOD that it lasts.
        """
        silent = now - (self._last_heard if self._last_heard is not None else self._waiting_since)
        if silent <= self.settings.sim_timeout:
            return None
        if not self.sim_lost:
            self.sim_lost = True
            self._ports.log("warning", f"no state from the sim for {silent:.1f} s; waiting for it "
                            f"(buffer kept: {self._buffer_size()} transitions)")
            self._lost_logged_at = now
            return "lost"
        if now - self._lost_logged_at >= LOST_LOG_PERIOD:
            self._ports.log("warning", f"still waiting for the sim ({silent:.0f} s)")
            self._lost_logged_at = now
        return "silent"

    def forget_sim(self) -> None:
        """The sim went silent: its reset answer and its partial states will not come."""
        self.abandon_reset()
        self._parts.clear()

    def reset_due(self, now: float) -> bool:
        """Between episodes: give up a reset unanswered for sim_timeout, or one whose state never came
        (the sim restarted); True when a new reset should be asked for."""
        if self.reset_pending and now - self._reset_requested_at > self.settings.sim_timeout:
            self._ports.log("warning", "reset got no answer in time; asking again")
            self.abandon_reset()
        if now - self._waiting_since > self.settings.sim_timeout and self._reset_stamp is not None:
            self._reset_stamp = None
        return not self.reset_pending and self._reset_stamp is None


def _point(msg: Any) -> np.ndarray:
    return np.array([msg.point.x, msg.point.y, msg.point.z])
