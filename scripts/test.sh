#!/usr/bin/env bash
# Set up .venv (first run only) and run the whole test suite.
#   scripts/test.sh               set up if needed, then run every test
#   scripts/test.sh --setup-only  only set up (CI does this before it cuts
#                                 the network off)
#   scripts/test.sh -k filter     extra arguments go to pytest
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
"$root/scripts/setup_venv.sh" "$root/requirements-test.txt"
[ "${1:-}" = "--setup-only" ] && exit 0
# DDS stays on this machine, on a domain of its own (test/conftest.py too)
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-73}"
export PATH="${QUAD_CBF_VENV:-$root/.venv}/bin:$PATH"
# compile the filter's kernels now (numba caches them on disk: about 20 s
# once after a change of quad_cbf_ros/core/filter/kernel.py, 0.5 s after),
# so that no test, nor a node a test starts, compiles them against a timeout
"${QUAD_CBF_VENV:-$root/.venv}/bin/python" -c \
    'from quad_cbf_ros.core.filter.safety_filter import SafetyFilter; SafetyFilter()'
exec "${QUAD_CBF_VENV:-$root/.venv}/bin/python" -m pytest -q "$@"
