#!/usr/bin/env bash
# Creates .venv (if missing or stale) and installs the project with its test extras.
# Needs only python3 >= 3.11 with venv and pip. Idempotent and quiet on a warm tree.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
stamp=.venv/.installed
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install --quiet --upgrade pip >/dev/null
  .venv/bin/python -m pip install --quiet -e ".[test]"
  touch "$stamp"
fi
