#!/usr/bin/env bash
# Sets up .venv and flies the default SITL demo (simulator + flight controller, lockstep).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/python tools/sitl_launch.py "$@"
