"""The report's tables and figures from stored runs with known curves (no training here).

Stored runs are written with the same ResultStore/build_summary the sweep uses; their curves are
chosen so the table entries can be computed by hand.
"""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from winflow_ros.analysis.metrics import SampleEfficiencySettings, ci_width
from winflow_ros.benchmark.report import write_report
from winflow_ros.benchmark.results import ResultStore, build_summary

SETTINGS = SampleEfficiencySettings(window=3, rel_tolerance=0.0, abs_tolerance=0.5)
EVAL_EVERY = 1000
POINTS = 25


def store_run(store: ResultStore, method: str, condition: str, seed: int, curve: list[float],
              counters: dict | None = None) -> None:
    phases = ["normal"] if condition == "normal" else ["normal", "fault"]
    records = []
    for phase_index, phase in enumerate(phases):
        for index, mean in enumerate(curve):
            phase_step = index * EVAL_EVERY
            records.append({
                "step": phase_index * (POINTS - 1) * EVAL_EVERY + phase_step, "phase": phase, "phase_step": phase_step,
                "eval_mean": float(mean), "eval_std": 1.0, "ci_width": ci_width(1.0, 10), "episodes": 10,
                "buffer_size": None, "wall_time_s": 60.0 * (index + 1),  # a minute per evaluation
            })
    spec = {
        "method": method, "condition": condition, "seed": seed, "normal_steps": (POINTS - 1) * EVAL_EVERY,
        "fault_steps": 0 if condition == "normal" else (POINTS - 1) * EVAL_EVERY, "eval_every": EVAL_EVERY,
        "eval_episodes": 10, "eval_seed": 1_000_000, "flownets_config": None,
    }
    result = {
        "run_id": f"{method}__{condition}__s{seed}", "spec": spec, "records": records,
        "measured_phase": "normal" if condition == "normal" else "fault", "method_config": {},
        "env_steps": spec["normal_steps"] + spec["fault_steps"], "counters": counters or {},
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
        store_run(store, "winflownets", "normal", seed, plateau(-3.0, 4, offset), {"sampled_return": -4.0 + seed})
        store_run(store, "ppo", "normal", seed, plateau(-12.0, 3, offset))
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
    assert list(rows) == ["SAC", "PPO", "CFlowNets", "WINFlowNets"]  # the paper's order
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


def test_every_method_is_paired_with_sac_by_seed(report):
    _, markdown = report
    rows = {(row[0], row[1]): row[2:] for row in table(markdown, "## Against SAC, paired by seed")}
    assert list(rows) == [("Normal", "PPO"), ("Normal", "CFlowNets"), ("Normal", "WINFlowNets"), ("AD", "WINFlowNets")]
    # Each seed's last 20 points: -3 + offset against SAC's -8 + offset, so every difference is +5.
    assert rows["Normal", "WINFlowNets"] == ["0, 1, 2", "-3.30, -3.00, -2.70", "-8.30, -8.00, -7.70",
                                             "+5.00 [+5.00, +5.00]", "-4.00, -3.00, -2.00"]
    assert rows["Normal", "PPO"][3:] == ["-4.00 [-4.00, -4.00]", "—, —, —"]  # no sampled return recorded
    assert rows["AD", "WINFlowNets"][3] == "+1.00 [+1.00, +1.00]"


def test_time_to_level_is_sacs_final_or_the_best_level_both_reach(report):
    _, markdown = report
    rows = {(row[0], row[1]): row[2:] for row in table(markdown, "## Time to a level")}
    # SAC's final (-8.00) is below WINFlowNets' whole plateau: WINFlowNets' 5-point windows are all at or
    # above it from index 4 on (reached at that window's last point, index 8), SAC's from index 2 (index 6).
    assert rows["Normal", "WINFlowNets"] == ["-8.00", "8,000 steps, 8.0 min", "6,000 steps, 6.0 min"]
    # PPO ends at -12, below SAC's final: the level is -12. SAC's windows reach it from index 2 on
    # ((-40 + 4 x -8) / 5 = -14.4 before), PPO's from index 3.
    assert rows["Normal", "PPO"] == ["-12.00", "7,000 steps, 7.0 min", "6,000 steps, 6.0 min"]
    assert rows["AD", "WINFlowNets"] == ["-10.00", "7,000 steps, 7.0 min", "5,000 steps, 5.0 min"]


def test_the_level_script_pairs_runs_of_two_folders_by_seed(report):
    out, _ = report
    runs = sorted((out / "runs").glob("sac__normal__s*.csv")) + sorted((out / "runs").glob("winflownets__normal__s*.csv"))
    script = Path(__file__).resolve().parents[1] / "bench" / "time_to_level.py"
    lines = subprocess.run([sys.executable, str(script), *map(str, runs)], check=True, capture_output=True,
                           text=True).stdout.splitlines()
    assert lines[0].startswith("level -8.30 (the lowest last window mean)")  # SAC seed 0 ends lowest
    assert f"  {out.name}/winflownets__normal__s0" in lines[4] and "from env step    8000" in lines[4]
    assert lines[-1] == (f"  {out.name}/winflownets__normal - {out.name}/sac__normal: +5.00 [+5.00, +5.00] "
                         "paired over seeds [0, 1, 2]")


def test_the_figures_are_written(report):
    out, markdown = report
    for name in ("curves_normal.png", "curves_actuator_damage.png", "ablation_normal.png", "ci_width_winflownets.png"):
        assert (out / "report" / name).read_bytes()[:4] == b"\x89PNG"
        assert f"]({name})" in markdown
    assert not (out / "report" / "curves_reduced_rom.png").exists()


def test_the_level_script_takes_the_finals_over_the_last_n_evaluations(report):
    """--last 22: WINFlowNets' last 22 trained points hold one -40 (index 3) and 21 at -3 + offset; SAC's are all
    at -8 + offset. Per seed (-40 + 21 (-3 + o)) / 22 - (-8 + o) = 73/22 - o/22, so the mean is 73/22."""
    out, _ = report
    runs = sorted((out / "runs").glob("sac__normal__s*.csv")) + sorted((out / "runs").glob("winflownets__normal__s*.csv"))
    script = Path(__file__).resolve().parents[1] / "bench" / "time_to_level.py"
    lines = subprocess.run([sys.executable, str(script), *map(str, runs), "--last", "22"], check=True,
                           capture_output=True, text=True).stdout.splitlines()
    assert "final performance (mean of the last 22 evaluations) per seed" in lines
    assert lines[-1].startswith(f"  {out.name}/winflownets__normal - {out.name}/sac__normal: {73 / 22:+.2f} [")
