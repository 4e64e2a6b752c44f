"""Where a transition lies in G's stored data, and whether the arm still does there what it did.

For each fresh transition the nearest stored transitions by G's input (s', a) or by the arm's input
(s, a) (standardised; StoredInputs): a transition within FAMILIAR_RATIO of the stored data's own
nearest-neighbour spacing is familiar (G has data there). G's error on a fresh transition against its
error on those neighbours is about 1 on an unchanged arm, however fast the arm moves or however exact G
has become, and higher where the arm no longer does what it did there: the fault monitor's local
signals (adaptation.episode_signals) per episode, and per transition the share of the arm the change
altered.

How much of the older data a change made wrong (`changed_share`, measured at each detection before G
trains on the episode, so G is still the model of the arm before the change): the share of the
transitions since the change whose G error exceeds CHANGED_RATIO times G's error on the older
transitions with the same (s, a), beyond the share of held-out older transitions that do. About 0.9
under actuator damage (every actuator is weaker), 0.1-0.4 under reduced ROM (only the steps that
reach the new stop), 0.01-0.02 on an unchanged arm (docs/learning.md, "How much of the old data a
change made wrong").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from winflow_ros.flownets.buffer import EpisodeReplayBuffer, evenly_spaced
from winflow_ros.flownets.networks import RetrievalNetwork

REFERENCE_SIZE = 8192   # stored transitions, evenly spaced, that stand for G's training data
SPACING_PROBES = 256    # of them, whose nearest neighbours among the rest give the data's own spacing
FAMILIAR_RATIO = 2.0    # a transition is familiar within this many spacings of the nearest stored one
NEIGHBOURS = 4          # stored neighbours per fresh transition whose error G's error there is compared with
ERROR_FLOOR = 1e-6      # keeps the local ratios finite where G's error is zero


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


def transition_errors(retrieval: RetrievalNetwork, obs: torch.Tensor, action: torch.Tensor,
                      next_obs: torch.Tensor) -> torch.Tensor:
    """G's squared parent error of each transition (mean over the state's dimensions), over any leading shape."""
    return (retrieval(next_obs, action) - obs).pow(2).mean(dim=-1)


def neighbour_errors(retrieval: RetrievalNetwork, hood: Neighbourhood) -> torch.Tensor:
    """(n,) G's mean error on each fresh transition's stored neighbours."""
    return transition_errors(retrieval, hood.obs, hood.action, hood.next_obs).mean(dim=1)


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
        ratio = (fresh + ERROR_FLOOR) / (neighbour_errors(retrieval, hood) + ERROR_FLOOR)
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
