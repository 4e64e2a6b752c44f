#!/usr/bin/env bash
# The main job: sim, fault injector, recorder and WINFlowNets policy as separate ROS 2 processes;
# trains online, switches a fault partway, writes a bag and a report. Options: scripts/run.sh --help
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$repo/scripts/ensure_venv.sh"
cd "$repo"
export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}"
exec "$repo/.venv/bin/python" -m winflow_ros.main_job "$@"
