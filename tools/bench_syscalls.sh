#!/usr/bin/env bash
# System calls per lockstep control period of the simulator and the flight controller, CAN on
# (the udploop bus, as the default demo), counted by `strace -c -f` over a 2.5 s flight.
#   bash tools/bench_syscalls.sh [CHECKOUT]    (default: this checkout; e.g. a `git archive` of
#                                               another commit, run with this .venv's python)
# Prints the FC's control steps and, per process, the sendto/recvfrom/poll/epoll_wait counts
# divided by the steps. Needs strace. Sockets on 127.0.0.1 only.
set -euo pipefail
HERE="$(cd "$(dirname "$0")/.." && pwd)"
CHECKOUT="$(cd "${1:-$HERE}" && pwd)"
PY="$HERE/.venv/bin/python"
command -v strace >/dev/null || { echo "bench_syscalls: strace is not installed" >&2; exit 2; }
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
printf 'name = "syscalls"\nsettle_s = 2.0\nthrust = 0.52\n\n[[event]]\nt = 0.2\narm = true\n\n[[event]]\nt = 0.5\neuler_deg = [30, 0, 0]\n' > "$TMP/s.toml"
cd "$CHECKOUT"
export PYTHONPATH="$CHECKOUT"
BASE=$("$PY" -c "from protocol.canbus import free_udploop_base as f; print(f())")
PORT=$("$PY" -c "from tools.procs import free_udp_port as f; print(f())")
GCS1=$("$PY" -c "from tools.procs import free_udp_port as f; print(f())")
GCS2=$("$PY" -c "from tools.procs import free_udp_port as f; print(f())")
SPEC="udploop:127.0.0.1:$BASE"
strace -c -f -o "$TMP/sim.txt" "$PY" -m sitl --lockstep --stand --quiet \
    --link "udpin:127.0.0.1:$PORT" --can "$SPEC" --actuators mavlink > "$TMP/sim.log" 2>&1 &
STRACE_PID=$!
sleep 1
timeout 120 strace -c -f -o "$TMP/fc.txt" "$PY" -m fc --lockstep --scenario "$TMP/s.toml" \
    --sim "udpout:127.0.0.1:$PORT" --gcs "$GCS1:0" --gcs "$GCS2:0" --tlog "$TMP/fc.tlog" \
    --params none --can "$SPEC" --can-log "$TMP/fc.asc" > "$TMP/fc.log" 2>&1 || true
SIM_PID=$(pgrep -P "$STRACE_PID" || true)
[ -n "$SIM_PID" ] && kill -TERM "$SIM_PID"
wait "$STRACE_PID" || true
STEPS=$(grep -o '[0-9]* control steps' "$TMP/fc.log" | cut -d' ' -f1)
echo "checkout $CHECKOUT: $STEPS control steps"
for who in fc sim; do
    awk -v who="$who" -v n="$STEPS" '$NF ~ /^(sendto|recvfrom|poll|epoll_wait)$/ {
        err = (NF == 6) ? $5 : 0
        printf "%s %-10s %6.2f per period (%.2f failed)\n", who, $NF, $4 / n, err / n }' \
        "$TMP/$who.txt"
done
