#!/usr/bin/env bash
# Refreshes the lock: resolves pyproject.toml's dependencies afresh in throw-away venvs and
# writes the exact versions to requirements/run.lock (the demo) and requirements/test.lock (the
# demo plus the test extra). bootstrap.sh installs exactly these; commit them together with the
# pyproject.toml change that asked for them, after a clean-clone run of `bash .ci/run`.
#   bash scripts/lock.sh            # both locks
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
freeze() {  # $1 venv: its packages as NAME==VERSION, without the project itself
  "$1/bin/python" -m pip freeze --all --exclude-editable | grep -v -i '^slerp-sitl' | LC_ALL=C sort -f
}
header() {
  printf '# %s: exact versions, written by `bash scripts/lock.sh` (%s, %s on %s).\n' \
    "$1" "$(date -u +%Y-%m-%d)" "$("$PY" -c 'import platform; print("CPython " + platform.python_version())')" "$(uname -m)"
  printf '# bootstrap.sh installs these with --no-deps; edit pyproject.toml, then rerun lock.sh.\n'
}
echo "lock: resolving the test extra (about a minute)..."
"$PY" -m venv "$work/test"
"$work/test/bin/python" -m pip install -q --upgrade pip setuptools wheel
"$work/test/bin/python" -m pip install -q ".[test]"
{ header "requirements/test.lock (the demo plus the test extra)"; freeze "$work/test"; } > requirements/test.lock
echo "lock: the demo's subset, within the same versions..."
"$PY" -m venv "$work/run"
"$work/run/bin/python" -m pip install -q -c requirements/test.lock pip setuptools wheel
"$work/run/bin/python" -m pip install -q -c requirements/test.lock .
{ header "requirements/run.lock (what the demo needs)"; freeze "$work/run"; } > requirements/run.lock
rm -rf build  # setuptools builds the non-editable installs above in the tree
echo "lock: wrote requirements/run.lock ($(grep -vc '^#' requirements/run.lock) packages) and requirements/test.lock ($(grep -vc '^#' requirements/test.lock))"
