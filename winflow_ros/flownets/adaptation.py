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
nearest to it in G's input (s', a) (standardised; adaptation.neighbourhood). A transition within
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
`adapt_target_rate` and training actions are drawn at `adapt_sampling_temperature`. From the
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

How much of the older data a change made wrong (`changed_share`, measured at each detection, before G
trains on the episode, so G is still the model of the arm before the change): the share of the
transitions since the change whose G error exceeds CHANGED_RATIO times G's error on the older
transitions with the same (s, a), beyond the share of held-out older transitions that do. About 0.9
under actuator damage (every actuator is weaker), 0.1-0.3 under reduced ROM (only the steps that
reach the new stop), 0.01-0.02 on an unchanged arm. With `adapt_share_follows_change` F's lasting
share is adapt_recent_fraction_after times it: a change that left most of the older data right
keeps F replaying it.

What each part does is measured in docs/learning.md ("Adapting to faults").
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from winflow_ros.flownets.buffer import EpisodeReplayBuffer, evenly_spaced
from winflow_ros.flownets.detector import ChangeDetector, Detection, DetectorSettings
from winflow_ros.flownets.losses.retrieval import retrieval_loss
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


REFERENCE_SIZE = 8192   # stored transitions, evenly spaced, that stand for G's training data
SPACING_PROBES = 256    # of them, whose nearest neighbours among the rest give the data's own spacing
FAMILIAR_RATIO = 2.0    # a transition is familiar within this many spacings of the nearest stored one
# signals of the familiar transitions only, skipped below min_share: the EpisodeSignals field holding that share
SHARE_TESTED = {"familiar": "familiar_share", "local": "familiar_share", "local_sa": "arm_familiar_share"}
RATIO_SIGNALS = ("local", "local_all", "local_sa")  # about 1 on an unchanged arm, whatever G's accuracy: detector_min_ratio applies
NEIGHBOURS = 4          # stored neighbours per fresh transition whose error G's error there is compared with
_ERROR_FLOOR = 1e-6     # keeps the local ratio finite where G's error is zero


# (env step, G's error, its error on the familiar transitions, their share, the local ratio on them and on all,
# the share familiar by the arm's input (s, a) and the local ratio on those)
SignalRecord = tuple[int, float, float | None, float | None, float | None, float | None, float | None, float | None]


@dataclass(frozen=True)
class Neighbourhood:
    """Where a fresh episode lies in G's stored data: each transition's novelty and its nearest stored ones."""

    novelty: np.ndarray                     # (n,) distance to the nearest stored input, in spacings
    obs: torch.Tensor                       # (n, NEIGHBOURS, S) the neighbours' parents s
    action: torch.Tensor                    # (n, NEIGHBOURS, A)
    next_obs: torch.Tensor                  # (n, NEIGHBOURS, S)

    @property
    def familiar(self) -> torch.Tensor:
        return torch.from_numpy(self.novelty <= FAMILIAR_RATIO)


class StoredInputs:
    """Reference inputs, standardised by their own spread (so joint velocities do not outweigh angles), and
    their median nearest-neighbour spacing: the scale at which an input counts as near them. Built once
    for many queries."""

    def __init__(self, reference_input: np.ndarray) -> None:
        reference = torch.from_numpy(np.ascontiguousarray(reference_input, dtype=np.float64))
        self.centre, self.spread = reference.mean(dim=0), reference.std(dim=0).clamp_min(1e-6)
        self.reference = (reference - self.centre) / self.spread
        probes = torch.from_numpy(evenly_spaced(len(reference), SPACING_PROBES))
        to_rest = torch.cdist(self.reference[probes], self.reference)
        to_rest[torch.arange(len(probes)), probes] = float("inf")  # a probe is not its own neighbour
        self.spacing = float(to_rest.min(dim=1).values.median().clamp_min(1e-9))
        self._reference32 = self.reference.float()  # covers()'s float32 form and its squared norms
        self._reference_norms = self._reference32.pow(2).sum(dim=1)

    def nearest(self, inputs: np.ndarray, count: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(each input's distance to its nearest reference input, in spacings: about 1 for an input drawn from
        the same distribution; the indices (n, count) of its count nearest reference inputs)."""
        query = (torch.from_numpy(np.ascontiguousarray(inputs, dtype=np.float64)) - self.centre) / self.spread
        distance, index = torch.cdist(query, self.reference).topk(min(count, len(self.reference)), dim=1, largest=False)
        return (distance[:, 0] / self.spacing).numpy(), index.numpy()

    def covers(self, inputs: np.ndarray) -> np.ndarray:
        """(n,) bool: within FAMILIAR_RATIO spacings of the nearest reference input (where a network trained
        on the reference has data). Asked at every F update, so in float32 from one matrix product
        (|q - r|^2 = |q|^2 + |r|^2 - 2 q.r), several times faster than cdist."""
        query = ((torch.from_numpy(np.ascontiguousarray(inputs, dtype=np.float64)) - self.centre) / self.spread).float()
        squared = query.pow(2).sum(dim=1, keepdim=True) + self._reference_norms - 2.0 * query @ self._reference32.T
        distance = squared.min(dim=1).values.clamp_min(0.0).sqrt()
        return (distance / self.spacing <= FAMILIAR_RATIO).numpy()


def nearest(reference_input: np.ndarray, episode_input: np.ndarray, count: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """StoredInputs(reference_input).nearest(episode_input, count): for G's (s', a) rows of an episode."""
    return StoredInputs(reference_input).nearest(episode_input, count)


def neighbourhood(stored: tuple[np.ndarray, np.ndarray, np.ndarray], action: np.ndarray,
                  next_obs: np.ndarray) -> Neighbourhood:
    """Where the transitions (·, action, next_obs) lie among the stored (obs, action, next_obs), by G's input (s', a)."""
    return _neighbourhood(stored, np.concatenate([stored[2], stored[1]], axis=1), np.concatenate([next_obs, action], axis=1))


def arm_input_neighbourhood(stored: tuple[np.ndarray, np.ndarray, np.ndarray], obs: np.ndarray,
                            action: np.ndarray) -> Neighbourhood:
    """Where the transitions (obs, action, ·) lie among the stored ones, by the arm's input (s, a)."""
    return _neighbourhood(stored, np.concatenate([stored[0], stored[1]], axis=1), np.concatenate([obs, action], axis=1))


def _neighbourhood(stored: tuple[np.ndarray, np.ndarray, np.ndarray], stored_key: np.ndarray,
                   fresh_key: np.ndarray) -> Neighbourhood:
    old_obs, old_action, old_next_obs = stored
    distance, index = nearest(stored_key, fresh_key, NEIGHBOURS)
    return Neighbourhood(distance, torch.from_numpy(old_obs[index]), torch.from_numpy(old_action[index]),
                         torch.from_numpy(old_next_obs[index]))


def newest_episode_neighbourhoods(buffer: EpisodeReplayBuffer,
                                  episode_length: int) -> tuple[Neighbourhood, Neighbourhood] | None:
    """The newest episode's neighbourhoods among the buffer's older transitions, by G's input and by the
    arm's input (None: too few yet)."""
    if buffer.size - episode_length < SPACING_PROBES:
        return None
    obs, action, next_obs = buffer.last_transitions(episode_length)
    stored = buffer.spread_transitions(episode_length, REFERENCE_SIZE)
    return neighbourhood(stored, action, next_obs), arm_input_neighbourhood(stored, obs, action)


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


def transition_errors(retrieval: RetrievalNetwork, obs: torch.Tensor, action: torch.Tensor,
                      next_obs: torch.Tensor) -> torch.Tensor:
    """G's squared parent error of each transition (mean over the state's dimensions), over any leading shape."""
    return (retrieval(next_obs, action) - obs).pow(2).mean(dim=-1)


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


def neighbour_errors(retrieval: RetrievalNetwork, hood: Neighbourhood) -> torch.Tensor:
    """(n,) G's mean error on each fresh transition's stored neighbours."""
    return transition_errors(retrieval, hood.obs, hood.action, hood.next_obs).mean(dim=1)


def _familiar_ratio(fresh: torch.Tensor, stored: torch.Tensor, familiar: torch.Tensor) -> tuple[float, float | None]:
    """(the share of familiar transitions, the local ratio on them; None where none is)."""
    share = float(familiar.float().mean())
    return share, (_ratio(fresh[familiar], stored[familiar]) if bool(familiar.any()) else None)


def _ratio(fresh: torch.Tensor, stored: torch.Tensor) -> float:
    """G's summed error on fresh transitions against its summed error on their stored neighbours."""
    return (float(fresh.sum()) + _ERROR_FLOOR) / (float(stored.sum()) + _ERROR_FLOOR)


CHANGED_PROBES = 1024  # older transitions held out of the reference: G's per-transition ratios where nothing changed
CHANGED_RATIO = 4.0    # a transition whose ratio exceeds this no longer does what the arm did there
CHANGED_WINDOW = 2048  # at most this many of the newest transitions are measured


def transition_ratios(retrieval: RetrievalNetwork, stored: tuple[np.ndarray, np.ndarray, np.ndarray],
                      obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """G's error on each transition over its mean error on the stored neighbours of the same (s, a), for the
    transitions familiar by (s, a) (local_sa per transition: about 1 where the arm still does what it did)."""
    hood = arm_input_neighbourhood(stored, obs, action)
    with torch.no_grad():
        fresh = transition_errors(retrieval, torch.from_numpy(obs), torch.from_numpy(action), torch.from_numpy(next_obs))
        ratio = (fresh + _ERROR_FLOOR) / (neighbour_errors(retrieval, hood) + _ERROR_FLOOR)
    return ratio[hood.familiar].numpy()


def changed_ratios(retrieval: RetrievalNetwork, buffer: EpisodeReplayBuffer,
                   window: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(the per-transition ratios of the newest `window` transitions, those of older transitions held out of the
    same reference) against the data older than the window; None with too little older data."""
    if window < 1 or buffer.size - window < REFERENCE_SIZE // 4:
        return None
    older = buffer.spread_transitions(window, REFERENCE_SIZE + CHANGED_PROBES)
    held_out = np.zeros(len(older[0]), dtype=bool)
    held_out[evenly_spaced(len(held_out), CHANGED_PROBES)] = True
    stored = tuple(part[~held_out] for part in older)
    return (transition_ratios(retrieval, stored, *buffer.last_transitions(window)),
            transition_ratios(retrieval, stored, *(part[held_out] for part in older)))


def changed_share(fresh_ratios: np.ndarray, older_ratios: np.ndarray, cut: float) -> float:
    """The share of fresh transitions whose ratio exceeds cut beyond the share of older ones that do (where
    the arm did not change), as a share of those that could: about 0 on an unchanged arm, 1 where nothing G
    knew of the arm still holds."""
    if len(fresh_ratios) == 0 or len(older_ratios) == 0:
        return 1.0
    fresh, older = float(np.mean(fresh_ratios > cut)), float(np.mean(older_ratios > cut))
    return float(np.clip((fresh - older) / max(1.0 - older, 1e-9), 0.0, 1.0))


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
        # share of the arm's transitions the last change made G's model miss (changed_share): how much of the
        # older data it made wrong, 1 where not measured
        self.changed = 1.0

    def test_episode(self, retrieval: RetrievalNetwork, buffer: EpisodeReplayBuffer, episode_length: int,
                     env_step: int, config: Any, precision: str) -> dict[str, Any] | None:
        """Test the episode just closed in buffer (not yet trained on); the detection record when a test fires."""
        obs, action, next_obs = buffer.last_transitions(episode_length)
        hood, arm_hood = newest_episode_neighbourhoods(buffer, episode_length) or (None, None)
        with matmul_precision(precision):
            record = self.observe_episode(
                retrieval, torch.from_numpy(obs), torch.from_numpy(action), torch.from_numpy(next_obs),
                env_step, config.adapt_steps if config.reaction else 0, hood, arm_hood,
                signal=config.detector_signal, min_share=config.detector_min_share,
                min_level=config.detector_min_ratio if config.detector_signal in RATIO_SIGNALS else 0.0,
            )
            if record is not None:
                # G has not trained on this episode yet: it is still the model of the arm before the change.
                window = min(max(env_step - record["change_step"], episode_length), CHANGED_WINDOW, buffer.size)
                ratios = changed_ratios(retrieval, buffer, window)
                self.changed = 1.0 if ratios is None else changed_share(*ratios, CHANGED_RATIO)
                record["changed_share"] = self.changed
        return record

    def observe_episode(
        self, retrieval: RetrievalNetwork, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor,
        env_step: int, react_for: int, hood: Neighbourhood | None = None, arm_hood: Neighbourhood | None = None, *,
        signal: str = "episode", min_share: float = 0.0, min_level: float = 0.0,
    ) -> dict[str, Any] | None:
        """Test one episode's transitions (before G trains on them); the detection record when a test fires.

        react_for: env steps of reaction to start on a detection (0: detect only). hood, arm_hood: where the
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
        if react_for > 0:
            self.reacting_from = detection.change_step
            self.reacting_until = env_step + react_for
        return record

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
            "changed": self.changed,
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
        self.changed = float(state.get("changed", 1.0))  # not kept before adapt_share_follows_change
