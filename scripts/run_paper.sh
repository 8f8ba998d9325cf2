#!/usr/bin/env bash
# Set up .venv (first run only), install the package and run the paper's
# two simulations through the ROS 2 graph (PyBullet, lockstep), on the
# rotor-level IF750A (spiral, barrel_roll) and as published on ideal
# actuators (spiral_paper, barrel_roll_paper), writing log.csv,
# metrics.json, figures and a rosbag2 bag into out/<scenario>/; then the
# fences beyond the box (issue 17), obstacles and takeoff_land, on both
# backends: through the graph into out/<scenario>/, offline (RK4) into
# out/<scenario>_offline/; and two vehicles in one fence keeping their
# distance (issue 18, two_vehicles: /quad1 and /quad2, each vehicle's files
# in out/two_vehicles/<vehicle>/), on both backends too.
# Extra arguments go to every quad_cbf_run call (e.g. --backend offline;
# the second run of obstacles, takeoff_land and two_vehicles is offline
# whatever they say).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
"$root/scripts/setup_venv.sh" "$root/requirements.txt"
venv="${QUAD_CBF_VENV:-$root/.venv}"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps "$root"
# compile the installed filter's kernels now (numba caches them by source
# path: once per install, about 20 s on two idle cores), not while the first
# run's graph waits for its cbf_filter; from / so that the installed copy,
# not this tree, is the one imported
(cd / && "$venv/bin/python" -c \
    'from quad_cbf_ros.core.filter import SafetyFilter; SafetyFilter()')
export PATH="$venv/bin:$PATH"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
for scenario in spiral barrel_roll spiral_paper barrel_roll_paper; do
  quad_cbf_run --scenario "$scenario" --out "out/$scenario" "$@"
done
for scenario in obstacles takeoff_land two_vehicles; do
  quad_cbf_run --scenario "$scenario" --out "out/$scenario" "$@"
  quad_cbf_run --scenario "$scenario" "$@" --backend offline --out "out/${scenario}_offline"
done
echo "results in $root/out/"
