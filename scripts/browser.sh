#!/usr/bin/env bash
# Makes sure a headless browser is here for the live view's browser test (tests/test_view_browser.py):
# installs Debian's chromium with apt-get when no chromium is on PATH. Idempotent; quiet when
# chromium is already present. Exit code 0 when chromium is there afterwards, 1 otherwise (the
# browser test then skips and says why).
set -uo pipefail
for name in chromium chromium-browser; do
  if command -v "$name" >/dev/null 2>&1; then
    exit 0
  fi
done
if ! command -v apt-get >/dev/null 2>&1; then
  echo "browser: no chromium and no apt-get here; the browser test will skip" >&2
  exit 1
fi
if [ "$(id -u)" != 0 ]; then
  echo "browser: no chromium, and apt-get needs root; the browser test will skip" >&2
  exit 1
fi
echo "browser: installing Debian's chromium (apt-get; about a minute)..." >&2
export DEBIAN_FRONTEND=noninteractive
if apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq chromium >/dev/null 2>&1; then
  echo "browser: chromium $(chromium --version 2>/dev/null | awk '{print $2}') installed" >&2
  exit 0
fi
echo "browser: could not install chromium (apt-get failed); the browser test will skip" >&2
exit 1
