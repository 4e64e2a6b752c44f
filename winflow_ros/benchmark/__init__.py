"""Offline benchmark (no ROS): methods x conditions x seeds on the Reacher arm, the paper's metrics,
tables and plots. Entry point: `benchmark` (winflow_ros.benchmark.cli:main); docs/experiments.md."""
