"""Analysis of runs, without ROS: bags -> records on one time line, the run metrics (one home for the
benchmark and the bag reports), the learning curve, the markdown report and the arm's clip.
Entry points: `analyze` (winflow_ros.analysis.cli:main), `python -m winflow_ros.analysis.clip`; docs/policy.md."""
