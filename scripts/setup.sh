#!/usr/bin/env bash
# Idempotent set-up: creates .venv with pinned dependencies, the CPU torch, this package and the
# hetero_il_msgs interfaces, lays hetero_il_ros into the venv's ament index (so `ros2 run` finds it
# once `source .venv/bin/activate` has set AMENT_PREFIX_PATH), and installs the test tools.
# Safe to run again: each step is skipped when already satisfied.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
quiet() { grep -v "^WARNING: Location" || true; }

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip 2>&1 | quiet
fi
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(torch.__version__ != '2.13.0+cpu')" 2>/dev/null; then
  echo "[setup] installing torch==2.13.0 (CPU build)"
  "$VENV/bin/pip" install -q torch==2.13.0 2>&1 | quiet
fi
echo "[setup] pinned dependencies"
"$VENV/bin/pip" install -q -r requirements.txt 2>&1 | quiet
echo "[setup] the live view (rerun-sdk, optional outside this venv)"
"$VENV/bin/pip" install -q -r requirements-viewer.txt 2>&1 | quiet
echo "[setup] hetero_il_ros (editable)"
"$VENV/bin/pip" install -q --no-deps --no-build-isolation -e . 2>&1 | quiet
echo "[setup] build tools for hetero_il_msgs"
"$VENV/bin/pip" install -q -r requirements-build.txt 2>&1 | quiet

# hetero_il_msgs: an ament_cmake interface package, built with plain CMake and installed INTO the
# venv, which the ros-jazzy-* wheels treat as a ROS prefix (no sourcing, no env vars needed).
# Rebuilt only when the source tree's hash differs from the one stored at install time, or when
# the installed package does not import.
MSGS_SRC=msg_schemas/hetero_il_msgs
MSGS_BUILD=build/hetero_il_msgs
VENV_ABS=$(cd "$VENV" && pwd)
MSGS_SHARE="$VENV_ABS/share/hetero_il_msgs"
msgs_hash=$(cd "$MSGS_SRC" && find . -type f -print0 | LC_ALL=C sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1)
if [ "$(cat "$MSGS_SHARE/.source-hash" 2>/dev/null)" = "$msgs_hash" ] \
    && "$VENV/bin/python" -c "import hetero_il_msgs.msg" 2>/dev/null; then
  echo "[setup] hetero_il_msgs up to date (skipped)"
else
  echo "[setup] building hetero_il_msgs into $VENV_ABS (log: $MSGS_BUILD/setup.log)"
  for tool in cmake c++; do
    command -v "$tool" >/dev/null || { echo "[setup] error: $tool not found (apt-get install cmake g++)" >&2; exit 1; }
  done
  # Always from a clean build dir: an old one keeps the generated code of removed messages (which
  # would be installed again) and caches the package paths of whatever prefix it was configured for.
  rm -rf "$MSGS_BUILD"
  mkdir -p "$MSGS_BUILD"
  log="$MSGS_BUILD/setup.log"
  if ! { cmake -S "$MSGS_SRC" -B "$MSGS_BUILD" -DCMAKE_PREFIX_PATH="$VENV_ABS" \
           -DCMAKE_INSTALL_PREFIX="$VENV_ABS" -DPython3_EXECUTABLE="$VENV_ABS/bin/python" \
           -DBUILD_TESTING=OFF \
         && cmake --build "$MSGS_BUILD" -j2 \
         && cmake --install "$MSGS_BUILD"; } >"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "[setup] error: hetero_il_msgs build failed, full log: $log" >&2
    exit 1
  fi
  # Files of a previous install that this one no longer has (a removed message): delete them.
  # pip cannot uninstall this package; the manifest kept here is the uninstall list.
  if [ -f "$MSGS_SHARE/.install-manifest" ]; then
    LC_ALL=C sort -u "$MSGS_SHARE/.install-manifest" >"$MSGS_BUILD/old-manifest"
    LC_ALL=C sort -u "$MSGS_BUILD/install_manifest.txt" >"$MSGS_BUILD/new-manifest"
    LC_ALL=C comm -23 "$MSGS_BUILD/old-manifest" "$MSGS_BUILD/new-manifest" | while IFS= read -r f; do
      case "$f" in "$VENV_ABS"/*) rm -f -- "$f" ;; esac
    done
  fi
  cp "$MSGS_BUILD/install_manifest.txt" "$MSGS_SHARE/.install-manifest"
  echo "$msgs_hash" >"$MSGS_SHARE/.source-hash"
fi

# ROS tooling: the venv is a ROS prefix; lay hetero_il_ros out there as colcon would (ament index
# marker, share/hetero_il_ros/package.xml, lib/hetero_il_ros/<executable>), and make activate set
# AMENT_PREFIX_PATH, which ros2 pkg / run / interface need. The hook block is replaced, never doubled.
"$VENV/bin/python" scripts/ament_prefix.py "$VENV"
sed -i '/^# >>> hetero_il_ros: ROS prefix >>>$/,/^# <<< hetero_il_ros: ROS prefix <<<$/d' "$VENV/bin/activate"
cat scripts/activate_hook.sh >>"$VENV/bin/activate"

# Test tools: colcon (the colcon build test) from the registry, and ros2cli for the tests that
# drive the suite through `ros2 ...`. ros2cli has no registry release for Jazzy: its wheels (pure
# Python, built from the ros2/ros2cli sources) are a test dependency kept beside the repository, in
# ../shared/tools/ros2cli (ROS2CLI_WHEELS overrides); without them those tests are skipped.
echo "[setup] test tools (requirements-test.txt)"
"$VENV/bin/pip" install -q -r requirements-test.txt 2>&1 | quiet
ROS2CLI_WHEELS=${ROS2CLI_WHEELS:-../shared/tools/ros2cli}
if compgen -G "$ROS2CLI_WHEELS/*.whl" >/dev/null; then
  echo "[setup] ros2cli from $ROS2CLI_WHEELS"
  "$VENV/bin/pip" install -q --no-deps "$ROS2CLI_WHEELS"/*.whl 2>&1 | quiet
else
  echo "[setup] no ros2cli wheels in $ROS2CLI_WHEELS: the ros2cli tests will be skipped"
fi
