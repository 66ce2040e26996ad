#!/usr/bin/env bash
# Soak (fault suite item 12): the realtime two-process chain for SOAK_S seconds (default 600), then
# re-render docs/reliability.md with its figures. Usage: scripts/soak.sh [SOAK_S]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-/tmp/venv/bin/python}
ROVER_HIL_SOAK_S=${1:-600} "$PY" -m pytest -q -m long -rxX tests/faults/test_f12_soak.py || true
"$PY" tests/faults/render_report.py
