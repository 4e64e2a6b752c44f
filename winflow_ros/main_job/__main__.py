"""`python -m winflow_ros.main_job`: the command line of winflow_ros.main_job.cli."""
import sys

from winflow_ros.main_job.cli import main

sys.exit(main())
