"""The report's tables and figures from stored runs with known curves (no training here).

Stored runs are written with the same ResultStore/build_summary the sweep uses; their curves are
chosen so the table entries can be computed by hand.
"""
import numpy as np
import pytest

from winflow_ros.analysis.metrics import SampleEfficiencySettings, ci_width
from winflow_ros.benchmark.report import write_report
from winflow_ros.benchmark.results import ResultStore, build_summary

SETTINGS = SampleEfficiencySettings(window=3, rel_tolerance=0.0, abs_tolerance=0.5)
EVAL_EVERY = 1000
POINTS = 25


def store_run(store: ResultStore, method: str, condition: str, seed: int, curve: list[float]) -> None:
    phases = ["normal"] if condition == "normal" else ["normal", "fault"]
    records = []
    for phase_index, phase in enumerate(phases):
        for index, mean in enumerate(curve):
            phase_step = index * EVAL_EVERY
            records.append({
                "step": phase_index * (POINTS - 1) * EVAL_EVERY + phase_step, "phase": phase, "phase_step": phase_step,
                "eval_mean": float(mean), "eval_std": 1.0, "ci_width": ci_width(1.0, 10), "episodes": 10,
                "buffer_size": None, "wall_time_s": float(index),
            })
    spec = {
        "method": method, "condition": condition, "seed": seed, "normal_steps": (POINTS - 1) * EVAL_EVERY,
        "fault_steps": 0 if condition == "normal" else (POINTS - 1) * EVAL_EVERY, "eval_every": EVAL_EVERY,
        "eval_episodes": 10, "eval_seed": 1_000_000, "flownets_config": None,
    }
    result = {
        "run_id": f"{method}__{condition}__s{seed}", "spec": spec, "records": records,
        "measured_phase": "normal" if condition == "normal" else "fault", "method_config": {},
        "env_steps": spec["normal_steps"] + spec["fault_steps"], "counters": {},
        "timing": {"wall_s": 60.0, "env_steps_per_s": 100.0}, "versions": {},
    }
    store.write_run(build_summary(result, SETTINGS), records)


def plateau(level: float, rise_points: int, offset: float = 0.0) -> list[float]:
    """-40 for the first rise_points evaluations, then `level` (+ offset)."""
    return [-40.0] * rise_points + [level + offset] * (POINTS - rise_points)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("report")
    store = ResultStore(tmp_path)
    for seed, offset in enumerate((-0.3, 0.0, 0.3)):
        store_run(store, "winflownets", "normal", seed, plateau(-3.0, 4, offset))
        store_run(store, "cflownets", "normal", seed, plateau(-5.0, 1, offset))
        store_run(store, "sac", "normal", seed, plateau(-8.0, 2, offset))
        store_run(store, "winflownets", "actuator_damage", seed, plateau(-9.0, 3, offset))
        store_run(store, "sac", "actuator_damage", seed, plateau(-10.0, 1, offset))
    return tmp_path, write_report(tmp_path, SETTINGS, lambda line: None).read_text()


def table(markdown: str, title: str) -> list[list[str]]:
    section = markdown.split(title)[1].split("\n## ")[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and not line.startswith("| ---")]
    return [[cell.strip() for cell in row.strip("|").split("|")] for row in rows[1:]]


def test_table_1_has_the_paper_layout_and_the_hand_computed_values(report):
    _, markdown = report
    rows = {row[0]: row[1:] for row in table(markdown, "## Table 1")}
    assert list(rows) == ["SAC", "CFlowNets", "WINFlowNets"]  # the paper's order
    # Seed mean of the WINFlowNets curve: -40 for 4 points then -3; its last 20 points are all -3.
    assert rows["WINFlowNets"][0] == "**-3.00 ± 0.00**"  # the best final performance is bold
    assert rows["CFlowNets"][0] == "-5.00 ± 0.00"
    # Stable from the first 3-window without a -40: index 4 for WINFlowNets, 1 for CFlowNets, 2 for SAC.
    assert rows["WINFlowNets"][1] == "4,000"
    assert rows["CFlowNets"][1] == "**1,000**"  # the fewest steps are bold
    assert rows["SAC"][1] == "2,000"


def test_table_2_lists_each_fault_with_final_performance_and_sample_efficiency(report):
    _, markdown = report
    rows = {row[0]: row[1:] for row in table(markdown, "## Table 2")}
    assert rows["WINFlowNets"][:2] == ["**-9.00 ± 0.00**", "3,000"]
    assert rows["SAC"][:2] == ["-10.00 ± 0.00", "**1,000**"]
    assert rows["SAC"][2:] == ["—", "—"]  # no reduced-ROM runs


def test_details_give_the_spread_over_seeds(report):
    _, markdown = report
    details = table(markdown, "## Per-run details")
    winflownets = next(row for row in details if row[:2] == ["WINFlowNets", "Normal"])
    assert winflownets[2] == "0, 1, 2"
    assert winflownets[3] == f"-3.00 ± {np.std([-3.3, -3.0, -2.7]):.2f}"
    assert winflownets[4] == "4,000, 4,000, 4,000"


def test_the_figures_are_written(report):
    out, markdown = report
    for name in ("curves_normal.png", "curves_actuator_damage.png", "ablation_normal.png", "ci_width_winflownets.png"):
        assert (out / "report" / name).read_bytes()[:4] == b"\x89PNG"
        assert f"]({name})" in markdown
    assert not (out / "report" / "curves_reduced_rom.png").exists()
