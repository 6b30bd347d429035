#!/usr/bin/env bash
# lerobot's own environment for `hetero-il export --format lerobot` (hetero_il_ros/lerobot_export.py says
# why it cannot share .venv).
# Idempotent: skipped while requirements-lerobot.txt is unchanged since the last install and lerobot imports.
# Large (torch with its CUDA libraries, ~3 GB) and a few minutes to create; made once, only if wanted.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${LEROBOT_VENV:-.venv-lerobot}
PY=${PYTHON:-python3}
quiet() { grep -v "^WARNING: Location" | grep -v "lerobot 0.4.4 requires" | grep -v "dependency resolver" || true; }

req_hash=$(sha256sum requirements-lerobot.txt | cut -d' ' -f1)
if [ "$(cat "$VENV/.requirements-hash" 2>/dev/null)" = "$req_hash" ] \
    && "$VENV/bin/python" -c "import lerobot.datasets.lerobot_dataset" 2>/dev/null; then
  echo "[setup-lerobot] $VENV up to date (skipped)"
  exit 0
fi
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
echo "[setup-lerobot] dependencies of lerobot.datasets into $VENV"
"$VENV/bin/pip" install -q -r requirements-lerobot.txt 2>&1 | quiet
echo "[setup-lerobot] lerobot 0.4.4 (without its pinned dependencies)"
"$VENV/bin/pip" install -q --no-deps lerobot==0.4.4 2>&1 | quiet
"$VENV/bin/python" -c "import lerobot.datasets.lerobot_dataset" \
  || { echo "[setup-lerobot] error: lerobot's dataset module does not import in $VENV" >&2; exit 1; }
echo "$req_hash" >"$VENV/.requirements-hash"
echo "[setup-lerobot] done: $VENV/bin/python"
