"""FaultMonitor: WINFlowNets notices a change of the arm from G's own error, and the reaction that follows.

Detection (always on in the dual phase): after every training episode the agent hands the monitor
the episode's transitions before G trains on them. Two CUSUM tests (detector.ChangeDetector) watch
- G's error on them, rising: the arm changed (a fault, or anything G no longer fits): "change";
- the error of a frozen copy of G taken at the last change (the model of the arm as it was before),
  falling back to where that copy fits: the arm returned to its earlier state (a repair): "revert".
Only a rise of the current error counts: a falling current error is G learning (after the start or
after a change), which is not a change of the arm; the frozen copy does not learn, so its error
falls only when the arm comes back.

Where G has data: for each transition of the fresh episode the monitor finds the stored transitions
nearest to it in G's input (s', a) (standardised; neighbours.neighbourhood). A transition within
FAMILIAR_RATIO of the stored data's own nearest-neighbour spacing is familiar; a policy moving into
states G has never seen raises G's error there without any fault, so the tests can leave those out.
The local signal compares, on the familiar transitions, G's error on the fresh ones with its error on
their stored neighbours: about the same on an unchanged arm, however fast the arm moves or however
exact G has become, and higher where the arm no longer does what it did there; local_all makes the
same comparison over every transition (a joint held at a new limit puts the arm in states a little
outside G's data, where only that fault shows). local_sa finds the neighbours by the arm's own input
(s, a) instead: a transition whose state and action the arm has seen before should lead where it led
then, so G's error there should match its neighbours'; a joint stopped at a new limit starts from a
familiar (s, a) and ends somewhere new, which the familiar cut by G's input (s', a) leaves out.
Which signal the tests watch is `detector_signal`
(a rise of a ratio counts from `detector_min_ratio`); every tested episode's values of all of them
are recorded (`signals`, docs/learning.md, "Adapting to faults").

Reaction (the `reaction` switch on): for `adapt_steps` env steps after a detection F's batches draw
`adapt_recent_fraction` of their transitions from those since the estimated change point (the
buffer keeps the older ones: what still holds, such as the target geometry and unaffected joints,
keeps being replayed), F takes `adapt_flow_updates_per_episode` updates per episode and G
`adapt_retrieval_updates` (a short G warm-up on the new arm), F's outflow copy follows at
`adapt_target_rate` and training actions are drawn at `adapt_sampling_temperature`. Each change
detection measures the actuators' authority (authority.py: the action's fitted effect on the state since
the change point, against the arm's before the first change); from the detection until a revert F's
discount follows it (adapt_horizon_power: a weaker arm takes longer to reach a target). From the
detection until the next one, G's batches draw `adapt_retrieval_recent_fraction` of their
transitions from those since the change, so G follows the arm as it is (and the detector's baseline
with it), and once the reaction ends F's batches draw `adapt_recent_fraction_after` of theirs from
them (0.5 by default; 0: uniform, which left F fitting a mixture of the two arms). Only part of
G's: F's batches keep drawing child states from the whole buffer and take their parents from G,
and a G fitted to the newest transitions alone has no data at the older ones (with 1.0 the flows
collapsed under reduced ROM). Over the same span `adapt_stale_inflow` says which
parent edges a step from before the change has in F's inflow: both, its observed (old-arm) edge
only, G's parents (of the arm since the change) only, or both only where data since the change lies
near its child state (`StoredInputs.covers`; G has data there) and its observed edge elsewhere.

How much of the older data a change made wrong (`changed_share`, neighbours.changed_share) goes
into each detection record. Below `adapt_react_min_change` the detection starts no reaction (G's
model of the arm before it still fits nearly everywhere; the reaction in progress goes on). From
`adapt_reset_min_change` on, F is re-initialised as `adapt_flow_reset` says (flow_reset; the agent
calls FlowUpdate.reset): its output layer by default, so it re-learns values on the arm as it is from
features and data that still hold. With `adapt_share_follows_change` F's lasting share is
adapt_recent_fraction_after times it.

What each part does is measured in docs/learning.md ("Adapting to faults").
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from winflow_ros.flownets.authority import NOMINAL_WINDOW, authority, window_effect
from winflow_ros.flownets.buffer import EpisodeReplayBuffer
from winflow_ros.flownets.detector import ChangeDetector, Detection, DetectorSettings
from winflow_ros.flownets.losses.retrieval import retrieval_loss
from winflow_ros.flownets.neighbours import (
    CHANGED_RATIO, CHANGED_WINDOW, ERROR_FLOOR, Neighbourhood, changed_ratios, changed_share, neighbour_errors,
    newest_episode_neighbourhoods, transition_errors,
)
from winflow_ros.flownets.networks import RetrievalNetwork, matmul_precision


@dataclass(frozen=True)
class BatchPlan:
    """How the updates after one episode sample and step: the reaction's settings, or the defaults."""

    recent_window: int      # transitions since the change point (0: uniform batches only)
    recent_fraction: float  # share of each F batch drawn from that window
    retrieval_recent_fraction: float  # share of each G batch drawn from it
    stale_inflow: str  # F's inflow at steps older than the window (config.STALE_INFLOWS; "both": as before the change)
    target_update_rate: float
    retrieval_updates: int
    flow_updates: int


# signals of the familiar transitions only, skipped below min_share: the EpisodeSignals field holding that share
SHARE_TESTED = {"familiar": "familiar_share", "local": "familiar_share", "local_sa": "arm_familiar_share"}
RATIO_SIGNALS = ("local", "local_all", "local_sa")  # about 1 on an unchanged arm, whatever G's accuracy: detector_min_ratio applies


# (env step, G's error, its error on the familiar transitions, their share, the local ratio on them and on all,
# the share familiar by the arm's input (s, a) and the local ratio on those)
SignalRecord = tuple[int, float, float | None, float | None, float | None, float | None, float | None, float | None]


@dataclass(frozen=True)
class EpisodeSignals:
    """One network's signals on one fresh episode (None where the neighbourhood is unknown or nothing is familiar)."""

    error: float                    # G's mean squared parent error on the whole episode
    familiar_error: float | None    # the same on its familiar transitions
    familiar_share: float | None
    local_ratio: float | None       # on the familiar transitions: sum of G's errors / sum of its neighbours' mean errors
    local_all_ratio: float | None   # the same over every transition of the episode
    arm_familiar_share: float | None = None  # the share of transitions familiar by the arm's input (s, a)
    local_sa_ratio: float | None = None      # the local ratio on those, against their neighbours by (s, a)

    def value(self, signal: str) -> float | None:
        return {"episode": self.error, "familiar": self.familiar_error, "local": self.local_ratio,
                "local_all": self.local_all_ratio, "local_sa": self.local_sa_ratio}[signal]

    def tested(self, signal: str, min_share: float) -> float | None:
        """The value the tests watch for this signal, None where the episode is not tested (no value, or
        for the familiar-only signals fewer than min_share of its transitions familiar)."""
        if signal in SHARE_TESTED and (getattr(self, SHARE_TESTED[signal]) or 0.0) < min_share:
            return None
        return self.value(signal)

    def as_record(self, env_step: int) -> SignalRecord:
        return (env_step, self.error, self.familiar_error, self.familiar_share, self.local_ratio, self.local_all_ratio,
                self.arm_familiar_share, self.local_sa_ratio)

    @classmethod
    def from_record(cls, record: Sequence[Any]) -> tuple[int, EpisodeSignals]:
        """(env step, signals) of an as_record() row; older rows (checkpoints, run JSONs) lack the later values."""
        env_step, error, *optional = record
        values = (list(optional) + [None] * 6)[:6]
        return int(env_step), cls(float(error), *(None if value is None else float(value) for value in values))


def episode_signals(retrieval: RetrievalNetwork, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor,
                    hood: Neighbourhood | None, arm_hood: Neighbourhood | None = None) -> EpisodeSignals:
    """G's signals on a fresh episode's transitions (no gradient); hood: its neighbourhood by G's input,
    arm_hood: by the arm's input (either None where unknown: those signals are None)."""
    with torch.no_grad():
        error = float(retrieval_loss(retrieval, obs, action, next_obs))
        if hood is None:
            return EpisodeSignals(error, None, None, None, None)
        fresh = transition_errors(retrieval, obs, action, next_obs)
        stored = neighbour_errors(retrieval, hood)
        familiar = hood.familiar
        share, ratio = _familiar_ratio(fresh, stored, familiar)
        familiar_error = float(fresh[familiar].mean()) if bool(familiar.any()) else None
        arm_share, sa_ratio = (None, None) if arm_hood is None else _familiar_ratio(
            fresh, neighbour_errors(retrieval, arm_hood), arm_hood.familiar)
        return EpisodeSignals(error, familiar_error, share, ratio, _ratio(fresh, stored), arm_share, sa_ratio)


def _familiar_ratio(fresh: torch.Tensor, stored: torch.Tensor, familiar: torch.Tensor) -> tuple[float, float | None]:
    """(the share of familiar transitions, the local ratio on them; None where none is)."""
    share = float(familiar.float().mean())
    return share, (_ratio(fresh[familiar], stored[familiar]) if bool(familiar.any()) else None)


def _ratio(fresh: torch.Tensor, stored: torch.Tensor) -> float:
    """G's summed error on fresh transitions against its summed error on their stored neighbours."""
    return (float(fresh.sum()) + ERROR_FLOOR) / (float(stored.sum()) + ERROR_FLOOR)


def detector_settings(config: Any) -> DetectorSettings:
    """The CUSUM's constants from a WINFlowNetsConfig."""
    return DetectorSettings(threshold=config.detector_threshold, drift=config.detector_drift,
                            min_spread=config.detector_min_spread)


class FaultMonitor:
    """Change and revert tests on G's error, the detections so far, and the reaction's window.

    The agent calls three things, once per dual-phase episode: test_episode (before G trains on
    the episode), plan (how the updates after it sample and step) and sampling_scale (its training
    actions' log-flow scale); the detection and every reaction to it live here.
    """

    def __init__(self, settings: DetectorSettings) -> None:
        self.change = ChangeDetector(settings, "up")
        self.revert = ChangeDetector(settings, "down")
        self.reference: RetrievalNetwork | None = None  # G as it was at the last change
        self.detections: list[dict[str, Any]] = []
        # EpisodeSignals.as_record() of every tested episode: the series a run's detector saw, so other
        # detector settings can be replayed on it offline (bench/bench_detector.py).
        self.signals: list[SignalRecord] = []
        self.reacting_from: int | None = None  # change point of the detection being reacted to
        self.reacting_until = 0                # env step the reaction ends at
        self.nominal_effect: np.ndarray | None = None  # the action's effect on the arm before the first change

    def test_episode(self, retrieval: RetrievalNetwork, buffer: EpisodeReplayBuffer, episode_length: int,
                     env_step: int, config: Any, precision: str) -> dict[str, Any] | None:
        """Test the episode just closed in buffer (not yet trained on); the detection record when a test fires."""
        obs, action, next_obs = buffer.last_transitions(episode_length)
        hood, arm_hood = newest_episode_neighbourhoods(buffer, episode_length) or (None, None)
        with matmul_precision(precision):
            record = self.observe_episode(
                retrieval, torch.from_numpy(obs), torch.from_numpy(action), torch.from_numpy(next_obs),
                env_step, hood, arm_hood,
                signal=config.detector_signal, min_share=config.detector_min_share,
                min_level=config.detector_min_ratio if config.detector_signal in RATIO_SIGNALS else 0.0,
            )
            if record is not None:
                # G has not trained on this episode yet: it is still the model of the arm before the change.
                since = min(max(env_step - record["change_step"], episode_length), buffer.size)
                ratios = changed_ratios(retrieval, buffer, min(since, CHANGED_WINDOW))
                record["changed_share"] = 1.0 if ratios is None else changed_share(*ratios, CHANGED_RATIO)
                if record["kind"] == "change":
                    self._measure_authority(record, buffer, since)
                self.react(record, config)
        return record

    def _measure_authority(self, record: dict[str, Any], buffer: EpisodeReplayBuffer, since: int) -> None:
        """record["authority"]: the actuators' authority over the `since` newest transitions, against the arm's
        before the first change (fitted at that detection only, from the NOMINAL_WINDOW transitions before its
        change point: a later detection's would mix arms); left out where either fit lacks data."""
        if sum(detection["kind"] == "change" for detection in self.detections) == 1:  # record is the first
            self.nominal_effect = window_effect(buffer, since, NOMINAL_WINDOW)
        effect = window_effect(buffer, 0, since)
        if effect is not None and self.nominal_effect is not None:
            record["authority"] = authority(effect, self.nominal_effect)

    def react(self, record: dict[str, Any], config: Any) -> None:
        """Decide the reaction to a detection and start it. record["reacted"]: a detection whose changed_share
        (1 where not measured) is below adapt_react_min_change found G's model of the arm before it still
        fitting nearly everywhere, so there is no change to react to and the reaction in progress (or none)
        and its change point go on. record["flow_reset"]: what of F the agent re-initialises (adapt_flow_reset
        from adapt_reset_min_change on, else "none"), so a rise of G's error without a change of the arm does
        not throw F's fit away."""
        share = float(record.get("changed_share", 1.0))
        record["reacted"] = bool(config.reaction and share >= config.adapt_react_min_change)
        record["flow_reset"] = (config.adapt_flow_reset if record["reacted"] and share >= config.adapt_reset_min_change
                                else "none")
        if record["reacted"] and config.adapt_steps > 0:
            self.reacting_from = record["change_step"]
            self.reacting_until = record["env_step"] + config.adapt_steps

    def observe_episode(
        self, retrieval: RetrievalNetwork, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor,
        env_step: int, hood: Neighbourhood | None = None, arm_hood: Neighbourhood | None = None, *,
        signal: str = "episode", min_share: float = 0.0, min_level: float = 0.0,
    ) -> dict[str, Any] | None:
        """Test one episode's transitions (before G trains on them); the detection record when a test fires.

        Detection only: react() decides and starts the reaction to it. hood, arm_hood: where the
        episode lies in G's older data by G's input and by the arm's (None: not known; only the whole-episode
        error is recorded, or nothing by the arm's input). signal: what
        the tests watch (EpisodeSignals.value); with "familiar", "local" or "local_sa" an episode with fewer than
        min_share of its transitions familiar is not tested. A rise none of whose episodes since the change
        point reaches min_level re-arms the change test without counting as a change.
        """
        current = episode_signals(retrieval, obs, action, next_obs, hood, arm_hood)
        self.signals.append(current.as_record(env_step))
        tested = current.tested(signal, min_share)
        if tested is None:
            return None
        detection: Detection | None = None
        kind = "change"
        if self.reference is not None:
            before = episode_signals(self.reference, obs, action, next_obs, hood, arm_hood).value(signal)
            detection = self.revert.update(before, env_step) if before is not None else None
            kind = "revert"
        changed = self.change.update(tested, env_step)
        if changed is not None and changed.peak_level < min_level:
            # No episode since the change point came near a changed arm's level (a ratio that only climbs
            # back towards 1): the test starts again, nothing else happens.
            self.change, changed = ChangeDetector(self.change.settings, "up"), None
        if detection is None:
            detection, kind = changed, "change"
        if detection is None:
            return None
        # One change, one detection: both tests start again from the new arm, and the copy of G is
        # the model of the arm before this change (dropped on a revert: the arm is back where G fits).
        settings = self.change.settings
        self.change, self.revert = ChangeDetector(settings, "up"), ChangeDetector(settings, "down")
        self.reference = None if kind == "revert" else self._frozen_copy(retrieval)
        record = {"kind": kind, "signal": tested, **detection.to_dict()}
        self.detections.append(record)
        return record

    @property
    def last_reaction(self) -> dict[str, Any] | None:
        """The last detection that was reacted to (records from before `reacted` existed all were), None before one.
        A detection that started no reaction (record["reacted"] False) left the reaction, its change point and
        what follows from them as they were."""
        return next((record for record in reversed(self.detections) if record.get("reacted", True)), None)

    @property
    def changed(self) -> float:
        """The changed_share of the last detection that was reacted to (the reaction's lasting share follows it): how
        much of the older data it made wrong (1 where not measured or none)."""
        reaction = self.last_reaction
        return 1.0 if reaction is None else float(reaction.get("changed_share", 1.0))

    @staticmethod
    def _frozen_copy(retrieval: RetrievalNetwork) -> RetrievalNetwork:
        reference = copy.deepcopy(retrieval)
        reference.requires_grad_(False)
        return reference

    def reacting(self, env_steps: int) -> bool:
        return self.reacting_from is not None and env_steps < self.reacting_until

    def sampling_scale(self, config: Any, scale: float, env_steps: int) -> float:
        """The log-flow scale of training actions: scale, divided by adapt_sampling_temperature while
        reacting to a detected change (wider sampling while F's values are stale)."""
        if config.reaction and self.reacting(env_steps):
            return scale / config.adapt_sampling_temperature
        return scale

    def discount(self, config: Any) -> float:
        """F's discount: from a reacting change detection that measured the actuators' authority on, until a reacting
        revert (the arm back as G knew it), 1 - (1 - discount) * authority ** adapt_horizon_power, else
        config.discount. Under a torque scaled by g the arm needs about 1/sqrt(g) times the steps to cover a
        distance, so its values need that much longer a horizon (power 0.5: 0.975 at a quarter of the torque,
        docs/learning.md, "Under damage the horizon is short")."""
        reaction = self.last_reaction
        if (config.reaction and reaction is not None and reaction["kind"] == "change"
                and "authority" in reaction):
            return 1.0 - (1.0 - config.discount) * float(reaction["authority"]) ** config.adapt_horizon_power
        return config.discount

    def plan(self, config: Any, env_steps: int, buffer_size: int) -> BatchPlan:
        """The sampling and update settings for the updates at env_steps."""
        if not config.reaction or self.reacting_from is None:
            return BatchPlan(0, 0.0, 0.0, "both", config.target_update_rate, config.retrieval_updates_per_episode,
                             config.flow_updates_per_episode)
        window = min(max(env_steps - self.reacting_from, 1), buffer_size)
        if not self.reacting(env_steps):
            # After the reaction G stays the model of the arm as it is now: its batches keep their share
            # of transitions since the change (else its error on fresh episodes rises again, a false change),
            # and so F's older steps keep the inflow chosen for a G that follows the arm; F's batches keep their
            # lasting share of them (uniform batches over a mostly old-arm buffer fit a mixture of the two arms).
            lasting = config.adapt_recent_fraction_after * (self.changed if config.adapt_share_follows_change else 1.0)
            return BatchPlan(window, lasting, config.adapt_retrieval_recent_fraction,
                             config.adapt_stale_inflow,
                             config.target_update_rate, config.retrieval_updates_per_episode,
                             config.flow_updates_per_episode)
        return BatchPlan(window, config.adapt_recent_fraction, config.adapt_retrieval_recent_fraction,
                         config.adapt_stale_inflow, config.adapt_target_rate, config.adapt_retrieval_updates,
                         config.adapt_flow_updates_per_episode)

    # ------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "change": self.change.state_dict(),
            "revert": self.revert.state_dict(),
            "reference": None if self.reference is None else self.reference.state_dict(),
            "detections": [dict(record) for record in self.detections],
            "signals": [list(pair) for pair in self.signals],
            "reacting_from": -1 if self.reacting_from is None else self.reacting_from,
            "reacting_until": self.reacting_until,
            "nominal_effect": None if self.nominal_effect is None else self.nominal_effect.tolist(),
        }

    def load_state_dict(self, state: dict[str, Any], retrieval: RetrievalNetwork) -> None:
        """Restore from state_dict(); retrieval is the agent's G (the shape of the frozen copy)."""
        self.change.load_state_dict(state["change"])
        self.revert.load_state_dict(state["revert"])
        if state["reference"] is None:
            self.reference = None
        else:
            self.reference = self._frozen_copy(retrieval)
            self.reference.load_state_dict(state["reference"])
        self.detections = [dict(record) for record in state["detections"]]
        # Checkpoints written before the series was kept have none (it starts at the resume), and
        # older ones have shorter records.
        self.signals = [signals.as_record(step) for step, signals in map(EpisodeSignals.from_record,
                                                                          state.get("signals", []))]
        start = int(state["reacting_from"])
        self.reacting_from = None if start < 0 else start
        self.reacting_until = int(state["reacting_until"])
        nominal = state.get("nominal_effect")  # checkpoints written before it was measured have none
        self.nominal_effect = None if nominal is None else np.asarray(nominal, dtype=np.float64)
