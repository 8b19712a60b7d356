#!/usr/bin/env bash
# Runs the Python test-suite (python/tests) in .venv-metaworld; the openpi compatibility tests
# run the real openpi-client from .venv-openpi, the LeRobot dataset tests LeRobot's own code from
# .venv-lerobot, in subprocesses.
# Usage: scripts/test_python.sh [pytest args...]   (set up first with scripts/setup_python.sh)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
MW="$ROOT/.venv-metaworld/bin/python"
OP="$ROOT/.venv-openpi/bin/python"
LR="$ROOT/.venv-lerobot/bin/python"
for p in "$MW" "$OP" "$LR"; do
  [[ -x "$p" ]] || { echo "[test_python] ERROR: $p missing; run scripts/setup_python.sh" >&2; exit 1; }
done
export MANIFLOW_OPENPI_PYTHON="$OP"
export MANIFLOW_LEROBOT_PYTHON="$LR"
cd "$ROOT/python"
start=$(date +%s%N)
set +e
"$MW" -m pytest -q -p no:cacheprovider --durations=8 "$@"
rc=$?
set -e
ms=$(( ($(date +%s%N) - start) / 1000000 ))
echo "[test_python] pytest exit $rc, wall $((ms / 1000)).$(( (ms % 1000) / 100 )) s"
exit $rc
