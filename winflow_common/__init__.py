"""Helpers shared by sim_bridge and winflow_ros (input checks, atomic files, processes, node start-up); imports neither."""
