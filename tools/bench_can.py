"""Benchmark the CAN path: frames per second through the loopback hub and the hub-less UDP
loopback bus (``udploop``, the default without vcan0), and round-trip latency through each
versus a UDP loopback round trip of a MAVLink HIL_ACTUATOR_CONTROLS packet.

    .venv/bin/python tools/bench_can.py [--quick] [--frames N] [--round-trips N]

Throughput: one sender process and one receiver (this process) on a fresh bus (hub, or
udploop with its default 8 slots); the baseline is python-can's ``virtual`` bus in-process (a
sender thread, the same receiver loop). The sender sends as fast as it can: udploop has no flow
control, so a receiver that falls behind loses frames (the "received" count says how many).
The frames are DroneCAN RawCommand transfers (8 bytes each) encoded by ``protocol.dronecan``.

Latency: an echo process answers every RawCommand with the same command (CAN: decoded by the
Reassembler and re-encoded; MAVLink: parsed by pymavlink's codec and re-packed). Both sides pay
encode + decode each way, so the difference is the transport's. Reported: median and 90th
percentile round trip, and the added one-way latency of CAN over MAVLink = (median difference)/2.

Everything stays on 127.0.0.1; every loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import can  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from protocol import canbus  # noqa: E402
from protocol import dronecan as dc  # noqa: E402

SENDER_NODE = 10
ECHO_NODE = 21
TIMEOUT_S = 60.0


def _frame(k: int) -> can.Message:
    cid, data = dc.encode_transfer(dc.RawCommand((k % 8192, 2048, 4096, 8191)), 16, SENDER_NODE,
                                   k & 31)[0]
    return can.Message(arbitration_id=cid, data=data, is_extended_id=True)


# ------------------------------------------------------------------------------- throughput


def _send_frames(bus: can.BusABC, n: int) -> None:
    for k in range(n):
        bus.send(_frame(k))


def _receive_frames(bus: can.BusABC, n: int) -> tuple[int, float, float]:
    """Receive until n frames or a 2 s silence; (count, first arrival, last arrival)."""
    count = 0
    first = last = 0.0
    deadline = time.monotonic() + TIMEOUT_S
    while count < n and time.monotonic() < deadline:
        msg = bus.recv(2.0)
        if msg is None:
            break
        last = time.perf_counter()
        if count == 0:
            first = last
        count += 1
    return count, first, last


def throughput_virtual(n: int) -> tuple[int, float]:
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    rx = can.Bus(channel, interface="virtual")
    tx = can.Bus(channel, interface="virtual")
    try:
        t0 = time.perf_counter()
        sender = threading.Thread(target=_send_frames, args=(tx, n))
        sender.start()
        count, _, last = _receive_frames(rx, n)
        sender.join()
    finally:
        rx.shutdown()
        tx.shutdown()
    return count, count / (last - t0)


def throughput_spec(spec: str, n: int) -> tuple[int, float]:
    rx = canbus.open_bus(spec)
    child = subprocess.Popen([sys.executable, __file__, "--child-send", spec, str(n)],
                             cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError("sender process did not start")
        child.stdout.readline()  # "go": it starts sending now
        t0 = time.perf_counter()
        count, _, last = _receive_frames(rx, n)
        child.wait(TIMEOUT_S)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        rx.shutdown()
    return count, count / (last - t0)


def _child_send(spec: str, n: int) -> None:
    bus = canbus.open_bus(spec)
    print("ready", flush=True)
    time.sleep(0.2)  # let the receiver get to its loop
    print("go", flush=True)
    _send_frames(bus, n)
    time.sleep(0.5)  # the hub drains to the receiver before we hang up (no-op for udploop)
    bus.shutdown()


# ---------------------------------------------------------------------------------- latency


def _percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def rtt_can(spec: str, rounds: int) -> list[float]:
    bus = canbus.open_bus(spec)
    child = subprocess.Popen([sys.executable, __file__, "--child-echo-can", spec, str(rounds)],
                             cwd=ROOT, stdout=subprocess.PIPE, text=True)
    rx = dc.Reassembler(local_node_id=SENDER_NODE)
    out: list[float] = []
    try:
        assert child.stdout is not None
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError("echo process did not start")
        deadline = time.monotonic() + TIMEOUT_S
        for k in range(rounds):
            if time.monotonic() > deadline:
                break
            cmd = dc.RawCommand.from_unit([0.5, 0.5, 0.5, (k % 100) / 100])
            t0 = time.perf_counter()
            for cid, data in dc.encode_transfer(cmd, 16, SENDER_NODE, k & 31):
                bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=True))
            while True:
                msg = bus.recv(2.0)
                if msg is None:
                    raise RuntimeError("CAN echo timed out")
                got = rx.feed(msg.arbitration_id, msg.data, time.monotonic())
                if got is not None and got.message == cmd:
                    out.append(time.perf_counter() - t0)
                    break
        child.wait(TIMEOUT_S)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        bus.shutdown()
    return out


def _child_echo_can(spec: str, rounds: int) -> None:
    bus = canbus.open_bus(spec)
    rx = dc.Reassembler(local_node_id=ECHO_NODE)
    print("ready", flush=True)
    done = 0
    deadline = time.monotonic() + TIMEOUT_S
    while done < rounds and time.monotonic() < deadline:
        msg = bus.recv(1.0)
        if msg is None:
            continue
        got = rx.feed(msg.arbitration_id, msg.data, time.monotonic())
        if got is None:
            continue
        for cid, data in dc.encode_transfer(got.message, 16, ECHO_NODE, done & 31):
            bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=True))
        done += 1
    bus.shutdown()


def _hil(mav: mavlink.MAVLink, k: int) -> bytes:
    controls = [0.5, 0.5, 0.5, (k % 100) / 100] + [0.0] * 12
    packed: bytes = mavlink.MAVLink_hil_actuator_controls_message(k, controls, 0, 0).pack(mav)
    return packed


def rtt_udp_mavlink(rounds: int) -> list[float]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    child = subprocess.Popen([sys.executable, __file__, "--child-echo-udp",
                              str(sock.getsockname()[1]), str(rounds)],
                             cwd=ROOT, stdout=subprocess.PIPE, text=True)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=1)
    out: list[float] = []
    try:
        assert child.stdout is not None
        peer = ("127.0.0.1", int(child.stdout.readline().split()[1]))
        for k in range(rounds):
            t0 = time.perf_counter()
            sock.sendto(_hil(mav, k), peer)
            data, _ = sock.recvfrom(2048)
            msgs = mav.parse_buffer(data)
            assert msgs and msgs[0].get_type() == "HIL_ACTUATOR_CONTROLS"
            out.append(time.perf_counter() - t0)
        child.wait(TIMEOUT_S)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        sock.close()
    return out


def _child_echo_udp(port: int, rounds: int) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(TIMEOUT_S)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    print("ready", sock.getsockname()[1], flush=True)
    for _ in range(rounds):
        try:
            data, addr = sock.recvfrom(2048)
        except TimeoutError:
            break
        msgs = mav.parse_buffer(data)
        if not msgs:
            continue
        m = msgs[0]
        sock.sendto(mavlink.MAVLink_hil_actuator_controls_message(
            m.time_usec, list(m.controls), m.mode, m.flags).pack(mav), addr)
    sock.close()


# ------------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer frames and round trips")
    p.add_argument("--frames", type=int, help="frames for the throughput runs")
    p.add_argument("--round-trips", type=int, help="round trips for the latency runs")
    p.add_argument("--child-send", nargs=2, help=argparse.SUPPRESS)
    p.add_argument("--child-echo-can", nargs=2, help=argparse.SUPPRESS)
    p.add_argument("--child-echo-udp", nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child_send:
        _child_send(args.child_send[0], int(args.child_send[1]))
        return 0
    if args.child_echo_can:
        _child_echo_can(args.child_echo_can[0], int(args.child_echo_can[1]))
        return 0
    if args.child_echo_udp:
        _child_echo_udp(int(args.child_echo_udp[0]), int(args.child_echo_udp[1]))
        return 0

    frames = args.frames or (2000 if args.quick else 20000)
    rounds = args.round_trips or (200 if args.quick else 2000)
    print(f"# bench_can: {frames} frames, {rounds} round trips"
          f"{' (--quick)' if args.quick else ''}; python {sys.version.split()[0]}, "
          f"python-can {can.__version__}")
    n_virtual, fps_virtual = throughput_virtual(frames)
    with canbus.start_hub() as hub:
        n_hub, fps_hub = throughput_spec(hub.spec, frames)
        rtt_hub = rtt_can(hub.spec, rounds)
    n_loop, fps_loop = throughput_spec(f"udploop:127.0.0.1:{canbus.free_udploop_base()}", frames)
    rtt_loop = rtt_can(f"udploop:127.0.0.1:{canbus.free_udploop_base()}", rounds)
    rtt_mav = rtt_udp_mavlink(rounds)

    print("\n## Throughput (RawCommand frames, one sender, one receiver)")
    print(f"virtual bus, in-process : {fps_virtual:10.0f} frames/s ({n_virtual}/{frames} received)")
    print(f"hub, across processes   : {fps_hub:10.0f} frames/s ({n_hub}/{frames} received)")
    print(f"udploop, across procs   : {fps_loop:10.0f} frames/s ({n_loop}/{frames} received)")
    print(f"hub / virtual           : {fps_hub / fps_virtual:10.3f}")
    print(f"udploop / virtual       : {fps_loop / fps_virtual:10.3f}")
    print(f"RawCommand at 1 kHz needs 1000 frames/s: headroom hub x{fps_hub / 1000:.0f}, "
          f"udploop x{fps_loop / 1000:.0f}")

    med_mav = statistics.median(rtt_mav)
    print("\n## Round trip (echo process, encode + decode both ways)")
    print(f"MAVLink over UDP  : median {med_mav * 1e6:8.0f} us  p90 "
          f"{_percentile(rtt_mav, 0.9) * 1e6:8.0f} us  ({len(rtt_mav)} round trips)")
    for name, rtt in (("CAN via hub", rtt_hub), ("CAN via udploop", rtt_loop)):
        med = statistics.median(rtt)
        print(f"{name:17} : median {med * 1e6:8.0f} us  p90 "
              f"{_percentile(rtt, 0.9) * 1e6:8.0f} us  ({len(rtt)} round trips); "
              f"x{med / med_mav:.2f} MAVLink, added one-way {(med - med_mav) / 2 * 1e6:.0f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
