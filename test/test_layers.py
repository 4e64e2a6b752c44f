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
            "winflow_ros/control", "winflow_ros/bags", "winflow_ros/analysis.py", "winflow_ros/flownets",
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

    code = ("import sys, winflow_ros.control.online, winflow_ros.analysis, winflow_ros.env.gym_env, winflow_common.graph; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & set(%r)))" % (ROS_MODULES,))
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert result.stdout.strip() == "[]"
