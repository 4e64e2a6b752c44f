"""Every benchmark report committed under docs/results/ is either what its committed runs/ give, or says it cannot be.

A report with its runs/ is redrawn in a scratch copy (benchmark report --check) and must match line for line,
so a table edited by hand, or runs changed after the report was written, fail here.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from winflow_ros.analysis import metrics
from winflow_ros.benchmark.cli import main as benchmark_main
from winflow_ros.benchmark.report import check_report

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
REDRAWABLE = sorted(path.parent.parent for path in RESULTS.glob("*/report/report.md"))
NOT_KEPT = sorted(path.parent for path in RESULTS.glob("*/report.md"))
NOT_REDRAWABLE_NOTE = "**Not redrawable.** The run JSONs behind this report were not kept"


def test_the_folders_are_found():
    assert len(REDRAWABLE) >= 2 and len(NOT_KEPT) >= 1


@pytest.mark.parametrize("folder", REDRAWABLE, ids=lambda path: path.name)
def test_a_committed_report_is_what_its_runs_give(folder, capsys):
    assert sorted((folder / "runs").glob("*.json")), f"{folder} has a report but no run JSONs"
    assert check_report(folder, metrics.SampleEfficiencySettings(), print) == []


@pytest.mark.parametrize("folder", NOT_KEPT, ids=lambda path: path.name)
def test_a_report_without_its_runs_says_it_cannot_be_redrawn(folder):
    assert not (folder / "runs").exists()
    assert NOT_REDRAWABLE_NOTE in (folder / "report.md").read_text("utf-8")


def test_check_reports_a_changed_table_and_leaves_the_folder_alone(tmp_path, capsys):
    folder = tmp_path / REDRAWABLE[0].name
    (folder / "report").mkdir(parents=True)
    for run in sorted((REDRAWABLE[0] / "runs").iterdir()):
        (folder / "runs").mkdir(exist_ok=True)
        (folder / "runs" / run.name).write_bytes(run.read_bytes())
    committed = (REDRAWABLE[0] / "report" / "report.md").read_text("utf-8")
    edited = committed.replace("| WINFlowNets |", "| WINFlowNets (edited) |", 1)
    assert edited != committed
    (folder / "report" / "report.md").write_text(edited, "utf-8")
    assert benchmark_main(["report", "--out", str(folder), "--check"]) == 1
    assert "WINFlowNets (edited)" in capsys.readouterr().out
    assert (folder / "report" / "report.md").read_text("utf-8") == edited  # unchanged
    assert sorted(path.name for path in (folder / "report").iterdir()) == ["report.md"]  # nothing drawn here
    (folder / "report" / "report.md").unlink()
    assert benchmark_main(["report", "--out", str(folder), "--check"]) == 2  # nothing to check against
