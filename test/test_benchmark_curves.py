"""The benchmark's learning-curve plots: the whole run with its fault switch, detections from the run JSONs,
the y-range fitted after the warm-up; redrawn by `benchmark report` from the stored runs (no training here)."""
import json

import numpy as np
import pytest

from winflow_ros.analysis.metrics import SampleEfficiencySettings, ci_width
from winflow_ros.benchmark import cli
from winflow_ros.benchmark.curve_groups import load_groups
from winflow_ros.benchmark.figures import fit_start, fitted_range
from winflow_ros.benchmark.results import ResultStore, build_summary

STEPS, EVAL_EVERY = 10_000, 1_000
ZERO_TORQUE = -10.4


def store_run(store: ResultStore, method: str, seed: int, normal: list[float], fault: list[float],
              method_config: dict, detections: list[dict] | None) -> None:
    records = [
        {"step": start + index * EVAL_EVERY, "phase": phase, "phase_step": index * EVAL_EVERY, "eval_mean": mean,
         "eval_std": 1.0, "ci_width": ci_width(1.0, 10), "episodes": 10, "buffer_size": None, "wall_time_s": 1.0}
        for phase, curve, start in (("normal", normal, 0), ("fault", fault, STEPS)) for index, mean in enumerate(curve)
    ]
    spec = {"method": method, "condition": "actuator_damage", "seed": seed, "normal_steps": STEPS,
            "fault_steps": STEPS, "eval_every": EVAL_EVERY, "eval_episodes": 10, "eval_seed": 1_000_000,
            "flownets_config": None}
    result = {"run_id": f"{method}__actuator_damage__s{seed}", "spec": spec, "records": records,
              "measured_phase": "fault", "method_config": method_config, "env_steps": 2 * STEPS, "counters": {},
              "detections": detections, "timing": {"wall_s": 1.0, "env_steps_per_s": 1.0}, "versions": {}}
    store.write_run(build_summary(result, SampleEfficiencySettings()), records)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = ResultStore(tmp_path_factory.mktemp("curves"))
    for seed in range(2):
        # A 3000-step warm-up at -70, then -5 before the switch and -8 rising to -6 after it.
        normal = [-70.0] * 4 + [-5.0 - 0.1 * seed] * 7
        fault = [float(value) for value in np.linspace(-8.0, -6.0, 11) + 0.1 * seed]
        store_run(store, "winflownets", seed, normal, fault, {"warmup_steps": 3000},
                  [{"kind": "change", "env_step": STEPS + 250 * (seed + 1), "signal": 0.05}])
        store_run(store, "sac", seed, [-40.0] + [-7.0] * 10, [-9.0] * 11, {"learning_starts": 100}, None)
    return store


def test_the_run_json_carries_the_detections_and_the_plot_reads_them(store):
    summary = json.loads(store.json_path("winflownets__actuator_damage__s1").read_text())
    assert [record["env_step"] for record in summary["detections"]] == [STEPS + 500]
    groups = load_groups(store, lambda line: None)
    assert groups["winflownets", "actuator_damage"].detection_steps() == [(STEPS + 250, "change"), (STEPS + 500, "change")]
    assert groups["sac", "actuator_damage"].detection_steps() == []  # no detector: null in its JSON


def test_the_curve_is_the_whole_run_with_the_switch(store):
    group = load_groups(store, lambda line: None)["winflownets", "actuator_damage"]
    assert group.switch_step == STEPS
    assert group.run_steps.tolist() == list(range(0, STEPS + 1, EVAL_EVERY)) + list(range(STEPS, 2 * STEPS + 1, EVAL_EVERY))
    assert group.run_band.mean[10:12].tolist() == pytest.approx([-5.05, -7.95])  # before and after the switch
    assert group.steps.tolist() == list(range(0, STEPS + 1, EVAL_EVERY))  # the tables keep the measured phase


def test_the_y_range_is_fitted_after_the_longest_warm_up(store):
    groups = list(load_groups(store, lambda line: None).values())
    assert fit_start(groups) == 3000  # WINFlowNets' warm-up, longer than a tenth of the normal phase
    low, high = fitted_range(groups, fit_start(groups), ZERO_TORQUE)
    assert -12 < low < ZERO_TORQUE  # the -70 and -40 warm-up values are clipped, the zero-torque level shown
    assert -5.0 < high <= 0.0


def test_benchmark_report_redraws_the_plots_from_the_run_jsons(store):
    png = store.report_dir / "curves_actuator_damage.png"
    assert cli.main(["report", "--out", str(store.out_dir)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG" and "](curves_actuator_damage.png)" in (store.report_dir / "report.md").read_text()
