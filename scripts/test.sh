#!/usr/bin/env bash
# Sets up .venv and runs the whole check: ruff, mypy, pytest. Exit code is non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh test
.venv/bin/ruff check geometry fc sitl protocol analysis view tools tests
.venv/bin/mypy
# two workers (pytest-xdist): most of the suite waits on real processes and the wall clock, so
# one worker keeps the 2 cores about half busy. --dist loadscope keeps each test module on one
# worker: its module fixtures are built once, and a module's PX4 instances are never shared.
.venv/bin/python -m pytest -q -n 2 --dist loadscope "$@"
