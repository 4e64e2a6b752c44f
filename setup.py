"""ament_python package winflow_ros: sim node, fault injector, WINFlowNets policy node, tools."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "winflow_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["winflow_ros", "winflow_ros.*", "sim_bridge", "sim_bridge.*", "winflow_common"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    extras_require={"test": ["pytest"]},
    zip_safe=True,
    maintainer="winflow_ros maintainers",
    maintainer_email="maintainers@winflow-ros.invalid",
    description="Adaptive ROS 2 controller that learns online with WINFlowNets and adapts to faults.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sim_node = sim_bridge.sim_node:main",
            "fault_injector = winflow_ros.nodes.fault_injector_node:main",
            "policy_node = winflow_ros.nodes.policy_node:main",
            "recorder = winflow_ros.nodes.recorder_node:main",
            "analyze = winflow_ros.analysis.cli:main",
            "reindex = winflow_ros.bags.bag_repair:main",
            "benchmark = winflow_ros.benchmark.cli:main",
        ],
    },
)
