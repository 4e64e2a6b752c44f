"""Launch the whole system on a ROS 2 install: recorder first, then the sim, the fault injector and the policy.

    ros2 launch winflow_ros winflow.launch.py bag:=runs/bag1 mode:=lockstep variant:=winflownets
    ros2 param set /fault_injector fault actuator_damage     # switch a fault while it trains
    ros2 run winflow_ros analyze runs/bag1                   # after Ctrl-C: learning curve + report

The parameter files are config/*.yaml from share/winflow_ros. The same system without `launch`
(a venv with the ROS wheels) is `python -m winflow_ros.main_job`, which also switches the fault
at the run's midpoint and writes the report itself.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, RegisterEventHandler
from launch.event_handlers import OnProcessStart
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from winflow_common import graph


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory("winflow_ros"), "config")
    mode = LaunchConfiguration("mode")
    # Per node: what this launch file sets beyond the node's parameter file (graph.NODES has the rest).
    overrides = {
        "recorder": {"output": LaunchConfiguration("bag"), "storage": LaunchConfiguration("storage")},
        "sim": {"mode": mode},
        "fault_injector": {},
        "policy": {"mode": mode, "variant": LaunchConfiguration("variant"),
                   "checkpoint_dir": LaunchConfiguration("checkpoint_dir"),
                   "resume": ParameterValue(LaunchConfiguration("resume"), value_type=bool)},
    }
    recorder, *nodes = [
        Node(package="winflow_ros", executable=spec.executable, name=spec.name, output="screen",
             parameters=[os.path.join(config, spec.params_file), overrides[spec.key]])
        for spec in graph.NODES
    ]
    return LaunchDescription([
        DeclareLaunchArgument("mode", default_value="lockstep", description="lockstep | realtime (sim and policy)"),
        DeclareLaunchArgument("variant", default_value="winflownets",
                              description="winflownets | cflownets | winflownets_v1 | winflownets_v2"),
        DeclareLaunchArgument("bag", default_value="", description="bag directory; empty: ./winflow_bag_<time>"),
        DeclareLaunchArgument("storage", default_value="mcap", description="mcap | sqlite3"),
        DeclareLaunchArgument("checkpoint_dir", default_value="",
                              description="policy checkpoints, resumed from at start; empty: $ROS_HOME/winflow_policy"),
        DeclareLaunchArgument("resume", default_value="true",
                              description="true: the policy continues from the checkpoint in checkpoint_dir; false: a new agent"),
        recorder,
        # The recorder comes first so that it hears the first messages of every other node.
        RegisterEventHandler(OnProcessStart(target_action=recorder, on_start=nodes)),
    ])
