"""`python -m winflow_ros.benchmark ...` is the `benchmark` executable."""
import sys

from winflow_ros.benchmark.cli import main

if __name__ == "__main__":
    sys.exit(main())
