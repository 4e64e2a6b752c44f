"""The run metrics, one home for the benchmark and the analysis of bags (pure numpy, no ROS, no torch).

A learning curve is a sequence of evaluation points: at each one the policy ran `n` deterministic
episodes and the point holds their mean dense return and its standard deviation. The definitions
here are the ones docs/experiments.md (the benchmark) and docs/policy.md (`analyze`) state: final
performance, sample efficiency, the across-seed band, recovery after a fault switch (its threshold,
the steps to reach it, the reference level it is measured against) and the fault monitor's
detection delay and false alarms.

Standard deviations of evaluation returns and of the final performance are population standard
deviations (numpy's default, ddof=0), as winflow_ros.flownets.trainer.evaluate reports them. The
across-seed bands are the 2.5-97.5 % percentiles of the bootstrapped mean over seeds: with 3 seeds a
t interval is 4.3 standard errors wide and reached above 0, the highest possible return; the
bootstrap band stays inside the range of the seeds' values. With 3 seeds it is nearly that range
and covers the true mean only about 75 % of the time (2 seeds: 51 %, 10 seeds: 90 %; simulated),
so it is labelled by its percentiles, not as a 95 % interval.

Recovery after a switch into a fault is measured against what a fresh learner reaches on that broken
arm (FRESH_LEARNER_LEVELS): a damaged arm can never reach its intact level again. SB3 SAC (default
hyperparameters) learned each broken arm from scratch (docs/benchmarks.md, "Reference levels on the
broken arm", has the command and every seed). After a repair (a switch to none) the reference is the
level before the first fault.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

FINAL_EVALUATIONS = 20  # the paper: mean and std of the last 20 evaluations
SAMPLED_EPISODES = 20  # training episodes (actions sampled from F) averaged for the sampled return

BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0  # the bands are a deterministic function of the curves


def ci_width(std: float, n: int) -> float:
    """The paper's 95% confidence-interval width of one evaluation point: 2 * std / sqrt(n)."""
    if n < 1:
        raise ValueError(f"ci_width needs n >= 1 rollouts, got {n}")
    return 2.0 * std / math.sqrt(n)


@dataclass(frozen=True)
class FinalPerformance:
    """Mean and std of the last `n` evaluation means (n = min(20, number of evaluations))."""

    mean: float
    std: float
    n: int


def final_performance(means: Sequence[float], last: int = FINAL_EVALUATIONS) -> FinalPerformance:
    """The paper's average final performance: mean and std of the last `last` evaluation means.

    A curve shorter than `last` uses all its points (FinalPerformance.n says how many)."""
    array = _finite_array(means, "means")
    if array.size == 0:
        raise ValueError("final performance of an empty curve")
    if last < 1:
        raise ValueError(f"final performance needs last >= 1, got {last}")
    tail = array[-last:]
    return FinalPerformance(mean=float(tail.mean()), std=float(tail.std()), n=int(tail.size))


@dataclass(frozen=True)
class SampleEfficiencySettings:
    """How 'the return has stabilised' is decided (see sample_efficiency)."""

    window: int = 5
    rel_tolerance: float = 0.05
    abs_tolerance: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 1:
            raise ValueError(f"sample-efficiency window must be an integer >= 1, got {self.window!r}")
        for name in ("rel_tolerance", "abs_tolerance"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"sample-efficiency {name} must be a finite number >= 0, got {value!r}")
        if self.rel_tolerance == 0 and self.abs_tolerance == 0:
            raise ValueError("sample-efficiency tolerances are both 0: the band would be empty")

    def band(self, final_mean: float) -> float:
        """Half-width of the tolerance band around the final performance."""
        return max(self.rel_tolerance * abs(final_mean), self.abs_tolerance)


def sample_efficiency(
    steps: Sequence[int],
    means: Sequence[float],
    settings: SampleEfficiencySettings = SampleEfficiencySettings(),
    final_mean: float | None = None,
) -> int | None:
    """Env steps until the curve has reached its final performance and stays there.

    With evaluation means y_0..y_{N-1} at steps s_0 < ... < s_{N-1}, final performance mu
    (final_performance(means).mean unless given), band half-width
    h = max(rel_tolerance * |mu|, abs_tolerance) and window W, the window means are
    w_i = mean(y_i .. y_{i+W-1}) for i = 0..N-W. The sample efficiency is s_i for the smallest i
    such that every w_k with k >= i lies within [mu - h, mu + h].

    Returns None when the curve has fewer than W points or its last window lies outside the band
    (it has not stabilised within the budget).
    """
    step_array = np.asarray(steps, dtype=np.int64)
    mean_array = _finite_array(means, "means")
    if step_array.shape != mean_array.shape:
        raise ValueError(f"steps ({step_array.size}) and means ({mean_array.size}) differ in length")
    if step_array.size > 1 and np.any(np.diff(step_array) <= 0):
        raise ValueError("evaluation steps must be strictly increasing")
    window = settings.window
    if mean_array.size < window:
        return None
    mu = final_performance(mean_array).mean if final_mean is None else final_mean
    half_width = settings.band(mu)
    window_means = moving_average(mean_array, window)
    inside = np.abs(window_means - mu) <= half_width + 1e-12
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    first = 0 if outside.size == 0 else int(outside[-1]) + 1
    return int(step_array[first])


@dataclass(frozen=True)
class SeedBand:
    """Across-seed mean curve with its bootstrap band (2.5-97.5 % percentiles); lower/upper are None for one seed."""

    mean: np.ndarray
    lower: np.ndarray | None
    upper: np.ndarray | None
    n_seeds: int


def seed_band(curves: Sequence[Sequence[float]]) -> SeedBand:
    """Mean over seeds of equally long curves, with the 2.5 and 97.5 percentiles of the mean over
    BOOTSTRAP_RESAMPLES resamples of the seeds (with replacement) at each point."""
    array = np.asarray(curves, dtype=np.float64)
    if array.ndim != 2 or array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"seed_band needs a non-empty (seeds, points) array, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError("seed_band: curves contain NaN or inf")
    mean = array.mean(axis=0)
    n = array.shape[0]
    if n == 1:
        return SeedBand(mean=mean, lower=None, upper=None, n_seeds=1)
    picks = np.random.default_rng(BOOTSTRAP_SEED).integers(0, n, size=(BOOTSTRAP_RESAMPLES, n))
    resampled_means = array[picks].mean(axis=1)                      # (resamples, points)
    lower, upper = np.percentile(resampled_means, [2.5, 97.5], axis=0)
    return SeedBand(mean=mean, lower=lower, upper=upper, n_seeds=n)


PAIRED_RESAMPLES = 10_000


def paired_interval(differences: Sequence[float], resamples: int = PAIRED_RESAMPLES) -> tuple[float, float]:
    """The 2.5-97.5 % percentile bootstrap interval of the mean of per-seed paired differences.

    Resamples the seeds' differences with replacement (a fixed generator: the interval is a function of
    the differences). With 3 seeds it is nearly their range: read it as that, not as a t interval."""
    array = _finite_array(differences, "differences")
    if array.size < 2:
        raise ValueError(f"a paired interval needs at least 2 differences, got {array.size}")
    draws = np.random.default_rng(BOOTSTRAP_SEED).choice(array, size=(resamples, array.size)).mean(axis=1)
    low, high = np.percentile(draws, [2.5, 97.5])
    return float(low), float(high)


@dataclass(frozen=True)
class PairedDifference:
    """One method's final minus another's on the seeds both ran: the mean and, with 2 or more seeds, its
    paired_interval (None with one seed)."""

    seeds: tuple[int, ...]
    mean: float
    interval: tuple[float, float] | None

    def __str__(self) -> str:
        interval = "" if self.interval is None else " [{:+.2f}, {:+.2f}]".format(*self.interval)
        return f"{self.mean:+.2f}{interval}"


def paired_difference(first: Mapping[int, float], second: Mapping[int, float],
                      resamples: int = PAIRED_RESAMPLES) -> PairedDifference | None:
    """first[seed] - second[seed] over the seeds in both maps ({seed: final}); None when they share none."""
    seeds = tuple(sorted(set(first) & set(second)))
    if not seeds:
        return None
    differences = [first[seed] - second[seed] for seed in seeds]
    interval = paired_interval(differences, resamples) if len(seeds) > 1 else None
    return PairedDifference(seeds=seeds, mean=float(np.mean(differences)), interval=interval)


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Means of every `window` consecutive values (len(values) - window + 1 of them)."""
    return np.convolve(values, np.ones(window) / window, mode="valid")


def _finite_array(values: Sequence[float], name: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf")
    return array


def curve_metrics(steps: Sequence[int], means: Sequence[float], settings: SampleEfficiencySettings) -> dict[str, float | int | None]:
    """Final performance and sample efficiency of one curve, as a JSON-friendly dict.

    The final performance never counts the evaluation at step 0 (before any training of the phase);
    final_evaluations says how many points it averages when the curve has fewer than 20 after it.
    """
    trained = [mean for step, mean in zip(steps, means) if step > 0]
    final = final_performance(trained or means)
    efficiency = sample_efficiency(steps, means, settings, final_mean=final.mean)
    return {
        "final_mean": final.mean,
        "final_std": final.std,
        "final_evaluations": final.n,
        "sample_efficiency_steps": efficiency,
    }


def recovery_threshold(reference: float, zero_torque: float, tolerance: float = 0.1) -> float:
    """The return a curve must reach to count as recovered: within `tolerance` of the reference's margin
    over zero torque when the reference is above zero torque (so falling back to zero torque never
    counts), else within tolerance x |reference| of it."""
    if not (math.isfinite(reference) and math.isfinite(zero_torque) and tolerance >= 0):
        raise ValueError(f"recovery threshold needs finite levels and tolerance >= 0, got {reference}, {zero_torque}, {tolerance}")
    if reference > zero_torque:
        return reference - tolerance * (reference - zero_torque)
    return reference - tolerance * abs(reference)


def steps_to_recover(steps: Sequence[int], values: Sequence[float], threshold: float, window: int = 1) -> int | None:
    """Steps (of the given axis, counted from the switch) until the curve reaches the threshold and stays there.

    With window means w_i = mean(values[i .. i+W-1]), recovery is at steps[i + W - 1] for the smallest i
    such that every w_k with k >= i is at or above the threshold: a window that touches the threshold
    and falls back is no recovery. None when the last window is below it or the curve is shorter than W.
    """
    step_array = np.asarray(steps, dtype=np.int64)
    value_array = _finite_array(values, "values")
    if step_array.shape != value_array.shape:
        raise ValueError(f"steps ({step_array.size}) and values ({value_array.size}) differ in length")
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"recovery window must be an integer >= 1, got {window!r}")
    if value_array.size < window:
        return None
    window_means = moving_average(value_array, window)
    below = np.flatnonzero(window_means < threshold - 1e-12)
    if below.size and below[-1] == window_means.size - 1:
        return None
    first = 0 if below.size == 0 else int(below[-1]) + 1
    return int(step_array[first + window - 1])


def level_reached_at(values: Sequence[float], level: float, window: int) -> int | None:
    """Index of the first value from which every mean of `window` consecutive values is at or above
    `level` (steps_to_recover on the points' own indices): where a curve reaches a level and stays."""
    return steps_to_recover(list(range(len(values))), values, level, window)


# Mean over seeds 0 and 1 of fresh SAC's final return (mean of its last 3 evaluations on the benchmark's
# 10 evaluation episodes) after FRESH_STEPS env steps under the fault: bench/bench_adaptation.py --sac
# (docs/results/adaptation/runs.json). Per seed: actuator damage -7.18, -7.15; reduced ROM -5.96, -5.18.
# None where it is not measured (combinations of effects).
FRESH_STEPS = 10_000
FRESH_LEARNER_LEVELS: dict[str, float] = {"actuator_damage": -7.16, "reduced_rom": -5.57}


def recovery_reference(fault: str, pre_fault_level: float | None, levels: Mapping[str, float] | None = None
                       ) -> tuple[float | None, str | None]:
    """(level, kind) that recovery after a switch to `fault` is measured against: the fault's fresh-learner
    level (levels, default FRESH_LEARNER_LEVELS) for a fault, the pre-fault level for a repair ('none');
    (None, None) where no level is known."""
    if fault == "none":
        reference, kind = pre_fault_level, "pre-fault"
    else:
        reference, kind = (FRESH_LEARNER_LEVELS if levels is None else levels).get(fault), "fresh learner"
    return (None, None) if reference is None else (reference, kind)


def first_detection(detection_steps: Sequence[int], switch_step: int, until_step: float) -> int | None:
    """Env step of the fault monitor's first detection after a switch at switch_step and at or before
    until_step (the next switch, inf for the last); None when it detected nothing there. The detection
    delay is this minus switch_step."""
    return next((step for step in detection_steps if switch_step < step <= until_step), None)


def false_alarms(detection_steps: Sequence[int], first_switch_step: float) -> int:
    """Detections at or before the first fault switch (inf: a run without a switch, every detection)."""
    return sum(1 for step in detection_steps if step <= first_switch_step)
