"""`python -m winflow_ros.analysis BAG ...` is the `analyze` executable."""
import sys

from winflow_ros.analysis.cli import main

if __name__ == "__main__":
    sys.exit(main())
