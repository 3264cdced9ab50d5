#!/usr/bin/env bash
# Create (or refresh) the project virtualenv .venv and install foldpath_ros into it.
# Idempotent: a second run only checks stamps and returns in about a second.
# Source scripts/env.sh afterwards (the other scripts do) to get AMENT_PREFIX_PATH etc.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${FOLDPATH_VENV:-$repo/.venv}"
python="${PYTHON:-python3.11}"
command -v "$python" >/dev/null 2>&1 || python=python3

if [ ! -x "$venv/bin/python" ]; then
    echo "[setup] creating virtualenv $venv"
    "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --upgrade pip
fi

req_stamp="$venv/.foldpath_requirements.sha"
req_hash="$(sha256sum "$repo/requirements.txt" | cut -d' ' -f1)"
if [ "$(cat "$req_stamp" 2>/dev/null)" != "$req_hash" ]; then
    echo "[setup] installing pinned requirements (first time: a few minutes)"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$repo/requirements.txt"
    echo "$req_hash" > "$req_stamp"
fi

# The package itself: editable, so source edits need no reinstall. Reinstalled when the
# packaging metadata changes (entry points, data files).
pkg_stamp="$venv/.foldpath_package.sha"
pkg_hash="$(cat "$repo/setup.py" "$repo/setup.cfg" "$repo/package.xml" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$pkg_stamp" 2>/dev/null)" != "$pkg_hash" ] || \
        [ ! -x "$venv/bin/planner" ]; then
    echo "[setup] installing foldpath_ros (editable)"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation --config-settings editable_mode=compat -e "$repo"
    echo "$pkg_hash" > "$pkg_stamp"
fi


# An editable install skips setup.py's data_files, so register the package in the venv's ament
# index by hand, the way colcon's --symlink-install does: marker file + share/ links.
index="$venv/share/ament_index/resource_index/packages"
mkdir -p "$index" "$venv/share/foldpath_ros"
: > "$index/foldpath_ros"
for item in package.xml configs models msg_docs; do
    ln -sfn "$repo/$item" "$venv/share/foldpath_ros/$item"
done

# `ros2 run foldpath_ros planner` looks for <prefix>/lib/foldpath_ros/planner; pip puts console
# scripts in bin/. Link them so the ament lookup finds an executable.
mkdir -p "$venv/lib/foldpath_ros"
for exe in planner foldpath demo_cell; do
    ln -sf "../../bin/$exe" "$venv/lib/foldpath_ros/$exe"
done
