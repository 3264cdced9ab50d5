#!/usr/bin/env bash
# The main job, end to end: the planner node on the shipped model and a demo cell (a scanner
# stand-in) as two processes talking over DDS. Prints the planned paths as a table and writes
# out/demo/demo_cell.png. Exits non-zero if any step failed.
#   MODEL=path/to/X.safetensors   another checkpoint or model set X.set.json (default: the
#                                 shipped set models/foldpath_small.set.json)
#   DEMO_ARGS="--category windows --seed 3"   demo cell options (or --mesh part.obj)
#   DEMO_OUT=folder               where the picture and the planner's log go (default out/demo)
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup_env.sh"
# shellcheck source=/dev/null
. "$repo/scripts/env.sh"

model="${MODEL:-$repo/models/foldpath_small.set.json}"
out="${DEMO_OUT:-$repo/out/demo}"
mkdir -p "$out"
if [ ! -f "$model" ]; then
    echo "demo: model $model not found (set MODEL=path/to/X.safetensors)" >&2
    exit 1
fi
# Keep the demo on this machine and off other people's ROS graphs unless told otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 1 ))}"
namespace="/demo_cell_$$"

# What `ros2 run foldpath_ros planner` runs: <prefix>/lib/foldpath_ros/planner.
planner="$VIRTUAL_ENV/lib/foldpath_ros/planner"
echo "demo: starting the planner node ($model), log in $out/planner.log"
"$planner" --ros-args -r __ns:="$namespace" -p model_path:="$model" >"$out/planner.log" 2>&1 &
planner_pid=$!
stop_planner() {
    if kill -0 "$planner_pid" 2>/dev/null; then
        kill -INT "$planner_pid" 2>/dev/null || true
        for _ in $(seq 100); do kill -0 "$planner_pid" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$planner_pid" 2>/dev/null || true
    fi
}
trap stop_planner EXIT

# shellcheck disable=SC2086
if python -m foldpath_ros.ros.demo_cell --png "$out/demo_cell.png" ${DEMO_ARGS:-} \
        --ros-args -r __ns:="$namespace"; then
    demo_status=0
else
    demo_status=$?
fi

kill -INT "$planner_pid" 2>/dev/null || true
if wait "$planner_pid"; then planner_status=0; else planner_status=$?; fi
trap - EXIT
if [ "$planner_status" -ne 0 ]; then
    echo "demo: the planner exited with status $planner_status; its log:" >&2
    tail -n 20 "$out/planner.log" >&2
fi
if [ "$demo_status" -ne 0 ] || [ "$planner_status" -ne 0 ]; then
    echo "demo: FAILED (demo cell $demo_status, planner $planner_status)" >&2
    exit 1
fi
echo "demo: the planner's last plan: $(grep -o 'plan [0-9a-f]\{12\}: .*' "$out/planner.log" | tail -n 1)"
echo "demo: OK (planner stopped cleanly with SIGINT; picture: $out/demo_cell.png)"
