"""The package layers, read from the source: winflow_common below sim_bridge below winflow_ros, no cycle.

Static (ast) so that an import inside a function counts as much as one at the top of a module.
"""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("winflow_common", "sim_bridge", "winflow_ros")  # bottom to top
ROS_MODULES = ("rclpy", "rcl_interfaces", "std_msgs", "sensor_msgs", "geometry_msgs", "std_srvs",
               "diagnostic_msgs", "rosgraph_msgs", "builtin_interfaces")
# Modules that hold a core (no ROS client library) by the design's rule: cores below, nodes as adapters.
ROS_FREE = ("sim_bridge/arm.py", "sim_bridge/faults.py", "sim_bridge/physics.py", "winflow_ros/env",
            "winflow_ros/control", "winflow_ros/bags", "winflow_ros/analysis", "winflow_ros/flownets",
            "winflow_ros/benchmark", "winflow_common/validation.py", "winflow_common/atomic_file.py",
            "winflow_common/progress.py")


def imported_modules(path: Path) -> set[str]:
    modules = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            modules.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            modules.add(node.module)
    return modules


def package_sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", PACKAGES)
def test_a_package_imports_only_the_packages_below_it(package):
    above = PACKAGES[PACKAGES.index(package) + 1:]
    offending = [f"{path.relative_to(ROOT)} imports {module}"
                 for path in package_sources(package) for module in sorted(imported_modules(path))
                 if module.split(".")[0] in above]
    assert offending == []


def test_the_cores_import_no_ros():
    paths = []
    for entry in ROS_FREE:
        target = ROOT / entry
        assert target.exists(), entry
        paths.extend(sorted(target.rglob("*.py")) if target.is_dir() else [target])
    offending = [f"{path.relative_to(ROOT)} imports {module}"
                 for path in paths for module in sorted(imported_modules(path))
                 if module.split(".")[0] in ROS_MODULES]
    assert offending == []


def test_the_cores_load_no_ros_when_imported():
    """The AST rule sees direct imports; this sees what importing the cores pulls in (graph.qos imports rclpy late)."""
    import subprocess
    import sys

    code = ("import sys, winflow_ros.control.online, winflow_ros.analysis.cli, winflow_ros.env.gym_env, winflow_common.graph; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & set(%r)))" % (ROS_MODULES,))
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert result.stdout.strip() == "[]"


# ---- sizes, sub-package layers, module cycles, the layer diagram (issue 14) ------------------------

MAX_MODULE_LINES = 400
MAX_CLASS_LINES = 250
# winflow_ros's sub-packages and the ones each may import (docs/architecture.md, "Layers"): a DAG.
SUBPACKAGE_DEPENDENCIES = {
    "env": set(),
    "flownets": {"env"},
    "control": {"env", "flownets"},
    "bags": set(),
    "analysis": {"env", "bags"},
    "benchmark": {"env", "flownets", "control", "analysis"},
    "nodes": {"env", "flownets", "control", "bags"},
    "main_job": {"analysis", "flownets"},
}
ARCHITECTURE = ROOT / "docs" / "architecture.md"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def source_modules() -> dict[str, Path]:
    """Every module of the three packages by its dotted name (a package by its __init__)."""
    return {module_name(path): path for package in PACKAGES for path in package_sources(package)}


def module_imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules of the three packages that `path` imports, each resolved to the most specific source
    module (`from a.b import c` is a.b.c when that is a module, else a.b); relative imports included."""
    own = module_name(path)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]

    def known(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(known(alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.update(known(f"{base}.{alias.name}") if f"{base}.{alias.name}" in modules else known(base)
                         for alias in node.names)
    return {name for name in found if name is not None and name != own}


def layer(module: str) -> str:
    """The layer a module belongs to: winflow_common, sim_bridge, or one of winflow_ros's sub-packages."""
    parts = module.split(".")
    return parts[1] if parts[0] == "winflow_ros" and len(parts) > 1 else parts[0]


def layer_graph() -> dict[str, set[str]]:
    """Each layer and the layers its modules import (winflow_ros's own __init__, which imports nothing, aside)."""
    modules = source_modules()
    graph = {layer(name): set() for name in modules if name != "winflow_ros"}
    for name, path in modules.items():
        if name != "winflow_ros":
            graph[layer(name)].update(layer(target) for target in module_imports(path, modules)
                                      if target != "winflow_ros" and layer(target) != layer(name))
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node, or with a self-loop (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1 or node in graph.get(node, ()):
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def implied(graph: dict[str, set[str]], source: str, target: str) -> bool:
    """True when `target` is reachable from `source` other than by the direct arrow between them."""
    todo = [node for node in graph[source] if node != target]
    seen = set(todo)
    while todo:
        node = todo.pop()
        if node == target:
            return True
        todo += [step for step in graph[node] if step not in seen]
        seen.update(graph[node])
    return False


def layer_diagram() -> str:
    """The layers as a mermaid graph from the source: an arrow A --> B means that A imports B; an arrow
    that a longer path already implies is left out. `(ROS)`: some module of the layer imports ROS."""
    graph = layer_graph()
    uses_ros = {layer(name) for name, path in source_modules().items()
                if any(module.split(".")[0] in ROS_MODULES for module in imported_modules(path))}

    def box(node: str) -> str:
        return f'{node}["{node}/{" (ROS)" if node in uses_ros else ""}"]'

    lines = ["flowchart TD", "  subgraph winflow_ros"]
    lines += [f"    {box(node)}" for node in sorted(graph) if node not in PACKAGES]
    lines += ["  end"] + [f"  {box(node)}" for node in PACKAGES[::-1] if node in graph]
    lines += [f"  {source} --> {target}" for source in sorted(graph) for target in sorted(graph[source])
              if not implied(graph, source, target)]
    return "\n".join(lines)


def documented_diagram() -> str:
    """The first mermaid block of docs/architecture.md."""
    text = ARCHITECTURE.read_text(encoding="utf-8")
    start = text.index("```mermaid\n") + len("```mermaid\n")
    return text[start:text.index("\n```", start)]


def documented_layout() -> tuple[set[str], set[str]]:
    """The folders and the modules that docs/architecture.md's Layout block names, as paths from the root.

    A line names a folder (`env/`) or modules (`task.py, gym_env.py`) before its description, two spaces
    of indent per level; a line indented as deep as the descriptions continues one.
    """
    text = ARCHITECTURE.read_text(encoding="utf-8")
    start = text.index("```\n", text.index("## Layout")) + len("```\n")
    folders, modules, path = set(), set(), []
    for line in text[start:text.index("\n```", start)].splitlines():
        indent = len(line) - len(line.lstrip())
        if indent >= 20:
            continue
        path = path[:indent // 2]
        for name in line.strip().split("  ")[0].split(", "):
            if name.endswith("/"):
                path.append(name.rstrip("/"))
                folders.add("/".join(path))
            else:
                modules.add("/".join(path + [name]))
    return folders, modules


def test_the_architecture_layout_names_every_folder_and_module_of_the_source():
    folders, modules = documented_layout()
    packages = {str(path.parent.relative_to(ROOT)) for package in PACKAGES
                for path in (ROOT / package).rglob("__init__.py")}
    sources = {str(path.relative_to(ROOT)) for package in PACKAGES for path in package_sources(package)
               if path.name not in ("__init__.py", "__main__.py")}
    assert (sorted(packages - folders), sorted(folders - packages)) == ([], []), "folders missing, folders gone"
    assert (sorted(sources - modules), sorted(modules - sources)) == ([], []), "modules missing, modules gone"


def test_no_module_over_400_lines_and_no_class_over_250():
    too_long = []
    for path in (path for package in PACKAGES for path in package_sources(package)):
        text = path.read_text(encoding="utf-8")
        if len(text.splitlines()) > MAX_MODULE_LINES:
            too_long.append(f"{path.relative_to(ROOT)}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef):
                first = min([node.lineno] + [decorator.lineno for decorator in node.decorator_list])
                if node.end_lineno - first + 1 > MAX_CLASS_LINES:
                    too_long.append(f"{path.relative_to(ROOT)}: class {node.name} {node.end_lineno - first + 1} lines")
    assert too_long == []


def test_the_allowed_subpackage_dependencies_form_a_dag():
    assert cycles(SUBPACKAGE_DEPENDENCIES) == []
    assert set().union(*SUBPACKAGE_DEPENDENCIES.values()) <= set(SUBPACKAGE_DEPENDENCIES)


def test_winflow_ros_subpackages_import_only_what_the_dag_allows():
    graph = layer_graph()
    subpackages = {node for node in graph if node not in PACKAGES}
    assert subpackages == set(SUBPACKAGE_DEPENDENCIES), "a new sub-package needs its place in SUBPACKAGE_DEPENDENCIES"
    offending = [f"{node} imports {target}" for node in sorted(subpackages)
                 for target in sorted(graph[node] & subpackages - SUBPACKAGE_DEPENDENCIES[node])]
    assert offending == []


def test_the_checks_see_a_cycle_and_an_implied_arrow():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"d"}, "e": set()}) == [["a", "b", "c"], ["d"]]
    assert implied({"a": {"b", "c"}, "b": {"c"}, "c": set()}, "a", "c")
    assert not implied({"a": {"b", "c"}, "b": {"c"}, "c": set()}, "a", "b")


def test_no_import_cycle_between_modules():
    modules = source_modules()
    assert cycles({name: module_imports(path, modules) for name, path in modules.items()}) == []


def test_the_architecture_diagram_is_the_import_graph():
    assert documented_diagram() == layer_diagram(), (
        "docs/architecture.md's layer diagram is out of date: replace it with `.venv/bin/python test/test_layers.py`")


if __name__ == "__main__":
    print(layer_diagram())
