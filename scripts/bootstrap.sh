#!/usr/bin/env bash
# Creates .venv and installs exactly the locked versions (requirements/*.lock), then the
# project itself (editable, no dependency resolution). Needs only python3 >= 3.11 with venv.
#   bash scripts/bootstrap.sh        # what the demo needs (numpy, pymavlink, python-can, ...)
#   bash scripts/bootstrap.sh test   # plus the test extra (pytest, ruff, mypy, MAVProxy, ...)
# Quiet when .venv is already up to date; prints what it installs when it is not.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
level=${1:-run}
case "$level" in
  run) lock=requirements/run.lock; about="the demo's packages (about 210 MB, 20-40 s)" ;;
  test) lock=requirements/test.lock; about="the test packages (about 2.5 GB: MAVProxy, casadi, numba, Ray, Dask; 1-3 min)" ;;
  *) echo "bootstrap.sh: unknown level '$level' (run or test)" >&2; exit 2 ;;
esac
stamp=.venv/.installed-$level
fresh() {  # $1 stamp, $2 lock: .venv was set up from that lock after its last change
  [ -x .venv/bin/python ] && [ -f "$1" ] && [ ! "$2" -nt "$1" ] && [ ! pyproject.toml -nt "$1" ]
}
if fresh "$stamp" "$lock"; then
  exit 0
fi
if [ "$level" = run ] && fresh .venv/.installed-test requirements/test.lock; then
  exit 0  # the test set includes the demo's
fi
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$PY" --version 2>&1)"
  "$PY" -m venv .venv
fi
echo "setup: installing $about from $lock"
# pip's own progress stays on; --no-deps: the lock already lists every package, nothing else comes in
# (machine-level pip settings may name index folders that do not exist: pip warns about each, not ours)
quiet_machine_notes() { grep -v "^WARNING: Location 'file:" >&2 || true; }
.venv/bin/python -m pip install --disable-pip-version-check --no-deps -r "$lock" 2> >(quiet_machine_notes)
.venv/bin/python -m pip check >/dev/null || { .venv/bin/python -m pip check >&2; exit 1; }
echo "setup: installing the project (editable)"
# PYTHONWARNINGS: setuptools warns that a folder named like the package may shadow it; here that
# folder is the package (the checkout), which is what an editable install is for
PYTHONWARNINGS=ignore .venv/bin/python -m pip install --disable-pip-version-check --quiet --no-deps --no-build-isolation -e . 2> >(quiet_machine_notes)
# byte-compile the project once: with PYTHONDONTWRITEBYTECODE set (as on some machines) Python
# still READS __pycache__, so each start of the launcher, FC and simulator need not recompile
# ~40 modules (a stale .pyc, after an edit, is ignored: Python checks the source's mtime)
.venv/bin/python -m compileall -q -j 0 geometry fc sitl protocol analysis view tools >/dev/null
touch "$stamp"
echo "setup: .venv ready ($(du -sh .venv | cut -f1))"
