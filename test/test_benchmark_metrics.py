"""The paper's metrics (winflow_ros.analysis.metrics) on hand-made curves, edge cases included."""
import math

import numpy as np
import pytest

from winflow_ros.analysis.metrics import (
    SampleEfficiencySettings,
    ci_width,
    curve_metrics,
    final_performance,
    sample_efficiency,
    seed_band,
)

STEPS = [1000 * index for index in range(12)]


def test_ci_width_is_two_std_over_sqrt_n():
    assert ci_width(3.0, 10) == pytest.approx(2 * 3.0 / math.sqrt(10))
    assert ci_width(0.0, 10) == 0.0
    with pytest.raises(ValueError, match="n >= 1"):
        ci_width(1.0, 0)


def test_final_performance_uses_the_last_20_evaluations():
    means = list(range(30))  # 0..29: the last 20 are 10..29
    final = final_performance(means)
    assert final.n == 20
    assert final.mean == pytest.approx(19.5)
    assert final.std == pytest.approx(np.std(np.arange(10, 30)))


def test_final_performance_of_a_short_curve_uses_every_point():
    final = final_performance([-10.0, -6.0, -5.0])
    assert (final.n, final.mean) == (3, pytest.approx(-7.0))
    assert final_performance([-4.0]).std == 0.0
    with pytest.raises(ValueError, match="empty"):
        final_performance([])
    with pytest.raises(ValueError, match="NaN"):
        final_performance([1.0, float("nan")])


def test_sample_efficiency_is_the_start_of_the_first_window_that_stays_in_the_band():
    # Rises to -4 and stays (the last 20 evaluations, hence the final performance, are all near -4).
    means = [-40.0, -20.0, -10.0, -5.0] + [-4.0, -4.1, -3.9] * 9
    steps = [1000 * index for index in range(len(means))]
    settings = SampleEfficiencySettings(window=3, rel_tolerance=0.0, abs_tolerance=0.5)
    # window means: i=2 (-10, -5, -4) = -6.33 is out; i=3 (-5, -4, -4.1) = -4.37 is in, and so is every later one.
    assert sample_efficiency(steps, means, settings) == steps[3]


def test_a_late_excursion_moves_the_sample_efficiency_after_it():
    means = [-4.0, -4.0, -4.0, -4.0, -9.0, -4.0, -4.0, -4.0, -4.0, -4.0, -4.0, -4.0]
    settings = SampleEfficiencySettings(window=2, rel_tolerance=0.0, abs_tolerance=0.5)
    # Every window holding the -9 (i = 3, 4) is out; i = 5 is the first of the stable tail.
    assert sample_efficiency(STEPS, means, settings) == STEPS[5]


def test_a_flat_curve_is_efficient_from_its_first_evaluation():
    means = [-4.0 + 0.1 * (-1) ** index for index in range(12)]
    assert sample_efficiency(STEPS, means, SampleEfficiencySettings(window=5)) == 0


def test_a_curve_still_rising_at_the_end_has_not_stabilised():
    means = [-40.0 + 3.0 * index for index in range(12)]  # -40 .. -7, the last window far above the mean
    assert sample_efficiency(STEPS, means, SampleEfficiencySettings(window=3)) is None


def test_fewer_evaluations_than_the_window_have_no_sample_efficiency():
    assert sample_efficiency(STEPS[:3], [-4.0, -4.0, -4.0], SampleEfficiencySettings(window=5)) is None


def test_the_band_is_relative_or_absolute_whichever_is_wider():
    settings = SampleEfficiencySettings(window=1, rel_tolerance=0.05, abs_tolerance=0.5)
    assert settings.band(-100.0) == pytest.approx(5.0)
    assert settings.band(-4.0) == pytest.approx(0.5)
    # One point 0.8 off a final level near -4 leaves the band (0.5); near -100 (band 5) it does not.
    assert sample_efficiency([0, 1, 2, 3], [-4.0, -4.8, -4.0, -4.0], settings, final_mean=-4.0) == 2
    assert sample_efficiency([0, 1, 2, 3], [-100.0, -100.8, -100.0, -100.0], settings, final_mean=-100.0) == 0


def test_sample_efficiency_refuses_bad_curves():
    settings = SampleEfficiencySettings()
    with pytest.raises(ValueError, match="differ in length"):
        sample_efficiency([0, 1], [1.0], settings)
    with pytest.raises(ValueError, match="strictly increasing"):
        sample_efficiency([0, 2, 1, 3, 4], [1.0] * 5, settings)
    with pytest.raises(ValueError, match="NaN or inf"):
        sample_efficiency(list(range(5)), [1.0, 1.0, float("inf"), 1.0, 1.0], settings)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"window": 0}, "window"),
        ({"window": 2.5}, "window"),
        ({"rel_tolerance": -0.1}, "rel_tolerance"),
        ({"abs_tolerance": float("nan")}, "abs_tolerance"),
        ({"rel_tolerance": 0.0, "abs_tolerance": 0.0}, "both 0"),
    ],
)
def test_sample_efficiency_settings_are_validated(values, message):
    with pytest.raises(ValueError, match=message):
        SampleEfficiencySettings(**values)


def test_curve_metrics_combines_final_performance_and_sample_efficiency():
    means = [-40.0, -4.0, -4.0, -4.0, -4.0, -4.0]
    values = curve_metrics([0, 10, 20, 30, 40, 50], means, SampleEfficiencySettings(window=2))
    # The step-0 evaluation (before any training) is never part of the final performance.
    assert values["final_evaluations"] == 5
    assert values["final_mean"] == pytest.approx(-4.0)
    # final mean -4: band max(0.5, 0.05*4) = 0.5; the window means -22, -4, ... are inside from i=1.
    assert values["sample_efficiency_steps"] == 10


def test_seed_band_is_a_bootstrap_interval_inside_the_seeds_range():
    curves = [[1.0, -0.5], [2.0, -4.0], [3.0, -0.2]]
    band = seed_band(curves)
    assert band.n_seeds == 3
    np.testing.assert_allclose(band.mean, [2.0, -1.5666666666666667])
    assert np.all(band.lower < band.mean) and np.all(band.mean < band.upper)
    # Unlike a 3-seed t interval (mean + 4.3 standard errors: +2.3 at the second point) it never leaves
    # the seeds' range, so it never claims a return above 0, the highest possible.
    assert np.all(band.lower >= np.min(curves, axis=0)) and np.all(band.upper <= np.max(curves, axis=0))
    assert band.upper[1] < 0
    # Resampling 3 seeds: the mean's 2.5 % quantile lies between the lowest seed and the mean.
    assert 1.0 <= band.lower[0] < 1.7 and 2.3 < band.upper[0] <= 3.0
    np.testing.assert_array_equal(seed_band(curves).lower, band.lower)  # deterministic


def test_one_seed_has_no_band():
    band = seed_band([[1.0, 2.0, 3.0]])
    assert band.lower is None and band.upper is None and band.n_seeds == 1
    with pytest.raises(ValueError, match="non-empty"):
        seed_band([])
