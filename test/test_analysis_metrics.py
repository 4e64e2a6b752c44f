"""The run metrics both the benchmark and the bag analysis use (winflow_ros.analysis.metrics): recovery, its
reference level, detections, on hand-made curves."""
import numpy as np
import pytest

from winflow_ros.analysis.metrics import (
    FRESH_LEARNER_LEVELS,
    false_alarms,
    first_detection,
    level_reached_at,
    moving_average,
    paired_difference,
    paired_interval,
    recovery_reference,
    recovery_threshold,
    steps_to_recover,
)

ZERO_TORQUE = -11.8


def test_the_recovery_threshold_is_a_fraction_of_the_margin_over_zero_torque():
    assert recovery_threshold(-10.0, ZERO_TORQUE, 0.1) == pytest.approx(-10.18)
    # At or below zero torque the margin would be negative: a fraction of |reference| instead.
    assert recovery_threshold(-20.0, ZERO_TORQUE, 0.1) == pytest.approx(-22.0)
    assert recovery_threshold(-10.0, ZERO_TORQUE, 0.0) == -10.0
    with pytest.raises(ValueError, match="finite"):
        recovery_threshold(float("nan"), ZERO_TORQUE)
    with pytest.raises(ValueError, match="tolerance"):
        recovery_threshold(-10.0, ZERO_TORQUE, -0.1)


def test_steps_to_recover_is_where_the_window_means_stay_above_the_threshold():
    steps = [100, 200, 300, 400, 500, 600]
    # Window 1: the -9 at 200 touches the threshold and falls back, no recovery; from 400 on it stays.
    assert steps_to_recover(steps, [-15.0, -9.0, -14.0, -9.0, -9.0, -9.0], threshold=-10.0) == 400
    # Window 2 means: -14.5, -12, -12, -11.5, -9: the last window (500-600) is the first to stay above.
    values = [-15.0, -14.0, -10.0, -14.0, -9.0, -9.0]
    assert moving_average(np.array(values), 2).tolist() == pytest.approx([-14.5, -12.0, -12.0, -11.5, -9.0])
    assert steps_to_recover(steps, values, threshold=-10.0, window=2) == 600
    assert steps_to_recover(steps, [-9.0] * 6, threshold=-10.0, window=3) == 300  # above from the start
    assert steps_to_recover(steps, [-9.0] * 5 + [-12.0], threshold=-10.0, window=1) is None  # fell back at the end
    assert steps_to_recover(steps[:2], [-9.0, -9.0], threshold=-10.0, window=3) is None  # shorter than W


def test_steps_to_recover_refuses_bad_curves():
    with pytest.raises(ValueError, match="differ in length"):
        steps_to_recover([1, 2], [1.0], threshold=0.0)
    with pytest.raises(ValueError, match="window"):
        steps_to_recover([1, 2], [1.0, 2.0], threshold=0.0, window=0)
    with pytest.raises(ValueError, match="NaN"):
        steps_to_recover([1, 2], [1.0, float("inf")], threshold=0.0)


def test_a_fault_is_measured_against_the_fresh_learner_and_a_repair_against_the_pre_fault_level():
    assert recovery_reference("actuator_damage", -5.0) == (FRESH_LEARNER_LEVELS["actuator_damage"], "fresh learner")
    assert recovery_reference("actuator_damage", -5.0, {"actuator_damage": -25.0}) == (-25.0, "fresh learner")
    assert recovery_reference("none", -5.0) == (-5.0, "pre-fault")
    # No level known: a combination of effects, a table without the fault, a repair with no episode before.
    assert recovery_reference("actuator_damage+reduced_rom", -5.0) == (None, None)
    assert recovery_reference("actuator_damage", -5.0, {}) == (None, None)
    assert recovery_reference("none", None) == (None, None)


def test_detections_after_a_switch_and_before_it():
    detections = [500, 1500, 2600]
    assert first_detection(detections, 1000, 2000) == 1500
    assert first_detection(detections, 1500, 2000) is None  # at the switch itself is before it
    assert first_detection(detections, 2000, float("inf")) == 2600
    assert false_alarms(detections, 1000) == 1
    assert false_alarms(detections, 1500) == 2  # at the switch still counts as before it
    assert false_alarms(detections, float("inf")) == 3
    assert false_alarms([], 1000) == 0


def test_the_paired_interval_lies_within_the_differences_and_is_a_function_of_them():
    low, high = paired_interval([0.1, 0.5, 0.3])
    assert 0.1 <= low < 0.3 < high <= 0.5
    assert paired_interval([0.1, 0.5, 0.3]) == (low, high)  # a fixed generator: the same interval again
    assert paired_interval([2.0, 2.0]) == (2.0, 2.0)
    for bad in ([1.0], [0.1, float("nan")]):
        with pytest.raises(ValueError):
            paired_interval(bad)


def test_the_paired_difference_uses_the_seeds_both_ran_and_their_interval():
    difference = paired_difference({0: -3.0, 1: -4.0, 2: -5.0, 7: 9.0}, {0: -3.5, 1: -4.1, 2: -5.3})
    assert difference.seeds == (0, 1, 2)
    assert difference.mean == pytest.approx((0.5 + 0.1 + 0.3) / 3)
    assert difference.interval == paired_interval([-3.0 - -3.5, -4.0 - -4.1, -5.0 - -5.3])
    assert str(difference) == "+0.30 [{:+.2f}, {:+.2f}]".format(*difference.interval)
    single = paired_difference({4: -3.0}, {4: -3.25})
    assert (single.seeds, single.interval, str(single)) == ((4,), None, "+0.25")
    assert paired_difference({0: -3.0}, {1: -3.0}) is None


def test_a_level_is_reached_where_every_later_window_mean_stays_at_or_above_it():
    values = [-9.0, -5.0, -4.0, -6.0, -4.0, -4.0, -4.0]
    assert level_reached_at(values, -5.0, 1) == 4  # -4.0 at index 2 falls back to -6.0
    assert level_reached_at(values, -5.0, 2) == 2  # windows (-4, -6) and (-6, -4) average -5.0: at the level counts
    assert level_reached_at(values, -3.0, 1) is None
    assert level_reached_at(values[:1], -10.0, 2) is None  # shorter than the window
