#!/usr/bin/env bash
# The test suite: unit tests of the pure cores, multi-process node tests over real DDS (loopback only),
# the colcon packaging test. Extra arguments go to pytest (e.g. scripts/test.sh -k physics).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$repo/scripts/ensure_venv.sh"
cd "$repo"
export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
exec "$repo/.venv/bin/python" -m pytest -q -p no:cacheprovider "$@"
