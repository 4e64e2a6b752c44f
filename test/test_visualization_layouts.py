"""The Foxglove layout and the RViz config in docs/ name only topics the graph has (no ROS, no Foxglove needed)."""
from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

from winflow_common import graph

DOCS = Path(__file__).resolve().parents[1] / "docs"
LAYOUT = DOCS / "foxglove" / "winflow_layout.json"
RVIZ = DOCS / "rviz" / "winflow.rviz"
GRAPH_TOPICS = {"/" + topic.name.lstrip("/") for topic in graph.TOPICS}


def _panels(tree: object) -> list[str]:
    """The panel ids of a Foxglove layout tree (a panel id, or a split with first and second)."""
    if isinstance(tree, str):
        return [tree]
    return _panels(tree["first"]) + _panels(tree["second"])


def _script_topics(source: str, name: str) -> list[str]:
    match = re.search(rf"export const {name}\s*=\s*(\[[^\]]*\]|\"[^\"]*\")", source)
    assert match, f"user script without `export const {name}`"
    return json.loads(match.group(1)) if match.group(1).startswith("[") else [json.loads(match.group(1))]


def test_the_foxglove_layout_names_graph_topics_only():
    layout = json.loads(LAYOUT.read_text())
    panels = layout["configById"]
    assert sorted(_panels(layout["layout"])) == sorted(panels)  # every panel placed, none missing
    scripts = layout["userNodes"].values()
    script_outputs = {topic for script in scripts for topic in _script_topics(script["sourceCode"], "output")}
    assert all(topic.startswith("/studio_script/") for topic in script_outputs)
    named = {topic for script in scripts for topic in _script_topics(script["sourceCode"], "inputs")}
    three_d = [config for panel, config in panels.items() if panel.startswith("3D!")]
    assert [set(config["topics"]) for config in three_d] == [{"/" + graph.ARM_MARKERS.name}]
    assert three_d[0]["followTf"] == "world"
    plotted = [path["value"] for panel, config in panels.items() if panel.split("!")[0] in ("Plot", "StateTransitions")
               for path in config["paths"]]
    named |= {path.split(".")[0] for path in plotted}  # a message path: /topic.field (topic names have no '.')
    assert {"/learning/episode_return", "/fault_events", "/learning/adaptation"} <= named
    unknown = named - script_outputs - GRAPH_TOPICS
    assert not unknown, f"topics not in winflow_common/graph.py: {unknown}"
    assert {path.split(".")[0] for path in plotted} & script_outputs == script_outputs  # every script output is drawn


def test_the_rviz_config_shows_the_arm_markers_in_the_world_frame():
    config = yaml.safe_load(RVIZ.read_text())["Visualization Manager"]
    assert config["Global Options"]["Fixed Frame"] == "world"
    topics = [display["Topic"]["Value"] for display in config["Displays"] if "Topic" in display]
    assert topics == ["/" + graph.ARM_MARKERS.name]
    assert set(topics) <= GRAPH_TOPICS
