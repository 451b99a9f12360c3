#!/usr/bin/env bash
# Sets up .venv and runs the whole check: ruff, mypy, pytest. Exit code is non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh test
.venv/bin/ruff check geometry fc sitl protocol analysis view tools tests
.venv/bin/mypy
.venv/bin/python -m pytest -q "$@"
