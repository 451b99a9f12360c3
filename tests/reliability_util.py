"""Shared helpers of the reliability tests: processes, summaries, scenarios, socket checks."""

from __future__ import annotations

import json
import math
import os
import re
import socket
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from tests.sitl_pair import free_udp_port, spawn, stop


def record(name: str, data: dict[str, object]) -> None:
    """Write figures for docs/RELIABILITY.md when RELIABILITY_RESULTS names a directory."""
    out = os.environ.get("RELIABILITY_RESULTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / f"{name}.json").write_text(json.dumps(data, indent=1, default=str))


@dataclass
class FcSummary:
    steps: int
    sim_ok: int
    sim_bad: int
    gcs_ok: int
    gcs_bad: int


@dataclass
class SimSummary:
    periods: int
    packets_in: int
    bad: int
    foreign: int
    out: int
    applied: int
    stale: int
    future: int
    invalid: int
    clamped: int
    resends: int


def fc_summary(log: str) -> FcSummary | None:
    m = re.search(r"(\d+) control steps, sim packets ok (\d+) bad (\d+), gcs packets ok (\d+) "
                  r"bad (\d+)", log)
    return None if m is None else FcSummary(*(int(x) for x in m.groups()))


def sim_summary(log: str) -> SimSummary | None:
    m = re.search(r"(\d+) periods .*?packets in (\d+) \(bad (\d+), foreign (\d+)\), out (\d+); "
                  r"commands applied (\d+), stale (\d+), future (\d+), invalid (\d+), "
                  r"clamped (\d+); resends (\d+)", log)
    return None if m is None else SimSummary(*(int(x) for x in m.groups()))


def free_ports(n: int) -> list[int]:
    """``n`` distinct free UDP ports on 127.0.0.1 (held open together while choosing)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def write_scenario(path: Path, events: list[str], duration_s: float | None = None,
                   settle_s: float = 1.0) -> Path:
    """A scenario TOML; each event is the body of one ``[[event]]`` table."""
    lines = ['name = "test"', "thrust = 0.52", f"settle_s = {settle_s}"]
    if duration_s is not None:
        lines.append(f"duration_s = {duration_s}")
    for ev in events:
        lines += ["", "[[event]]", ev]
    path.write_text("\n".join(lines) + "\n")
    return path


def angle_deg(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    d = abs(sum(x * y for x, y in zip(a, b, strict=True)))
    return math.degrees(2.0 * math.acos(min(1.0, d)))


class Procs:
    """Real processes started for one test; all stopped (SIGTERM, then SIGKILL) at exit."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        p = spawn(argv, self.tmp / f"{name}.log")
        self.procs[name] = p
        return p

    def stop(self, name: str) -> int | None:
        p = self.procs.get(name)
        return stop(p)

    def log(self, name: str) -> str:
        p = self.tmp / f"{name}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n{self.log(n)[-2500:]}" for n in self.procs)

    def stop_all(self) -> None:
        for p in reversed(list(self.procs.values())):
            stop(p)


@contextmanager
def processes(tmp: Path) -> Iterator[Procs]:
    procs = Procs(tmp)
    try:
        yield procs
    finally:
        procs.stop_all()


def sim_argv(port: int, *extra: str, lockstep: bool = True, stand: bool = True) -> list[str]:
    argv = ["-m", "sitl", "--link", f"udpin:127.0.0.1:{port}"]
    if lockstep:
        argv.append("--lockstep")
    if stand:
        argv.append("--stand")
    return argv + list(extra)


def fc_argv(sim_port: int, gcs: str, tmp: Path, *extra: str, lockstep: bool = True) -> list[str]:
    argv = ["-m", "fc", "--sim", f"udpout:127.0.0.1:{sim_port}", "--gcs", gcs,
            "--tlog", str(tmp / "fc.tlog"), "--params", "none"]
    if lockstep:
        argv.append("--lockstep")
    return argv + list(extra)


def udp_drops(port: int) -> int:
    """Datagrams the kernel dropped on the 127.0.0.1 UDP socket bound to ``port``."""
    want = f"0100007F:{port:04X}"
    with open("/proc/net/udp") as f:
        for line in f.readlines()[1:]:
            parts = line.split()
            if parts[1] == want:
                return int(parts[-1])
    return 0


class Sender:
    """A plain UDP socket on 127.0.0.1 that sends raw datagrams to loopback ports."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)

    def send(self, data: bytes, port: int) -> bool:
        try:
            self.sock.sendto(data, ("127.0.0.1", port))
            return True
        except BlockingIOError:
            return False
        except OSError:
            return False

    def close(self) -> None:
        self.sock.close()


__all__ = ["free_udp_port", "Procs", "processes", "Sender"]


class Gcs:
    """A minimal ground station on its own 127.0.0.1 socket, optionally signing (pymavlink).

    ``port``: bind here (0 = any). It sends to ``peer`` (the FC's ground-station socket); with
    ``key`` it signs what it sends and verifies what it receives (bad signatures are dropped by
    pymavlink as BAD_DATA and counted in ``bad``).
    """

    def __init__(self, port: int = 0, peer: tuple[str, int] | None = None, sysid: int = 255,
                 compid: int = 190, key: bytes | None = None, link_id: int = 0) -> None:
        import time as _time

        from pymavlink.dialects.v20 import common as mavlink

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.02)
        self.peer = peer
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = int((_time.time() - 1420070400) * 100000)
        self.bad = 0
        self.inbox: list[object] = []

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def send(self, msg: object, peer: tuple[str, int] | None = None) -> bytes:
        """Pack and send; returns the exact bytes (for replays)."""
        data: bytes = msg.pack(self.mav)  # type: ignore[attr-defined]
        self.mav.seq = (self.mav.seq + 1) % 256
        self.send_raw(data, peer)
        return data

    def send_raw(self, data: bytes, peer: tuple[str, int] | None = None) -> None:
        dest = peer or self.peer
        assert dest is not None, "no peer yet"
        self.sock.sendto(data, dest)

    def poll(self) -> list[object]:
        """Everything received now (non-blocking after a 20 ms wait)."""
        out: list[object] = []
        self.sock.settimeout(0.02)
        for i in range(512):
            if i == 1:
                self.sock.setblocking(False)  # the first waits up to 20 ms, the rest drain
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                break
            except OSError:
                break
            if self.peer is None:
                self.peer = addr
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:
                self.bad += 1
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                else:
                    out.append(m)
        return out

    def recv(self, kind: str | tuple[str, ...], timeout: float, cond=None,  # type: ignore[no-untyped-def]
             tick=None):
        """The first message of ``kind`` meeting ``cond`` within ``timeout`` s (or None);
        ``tick()`` runs about every 20 ms meanwhile (e.g. to stream a setpoint)."""
        import time as _time

        kinds = (kind,) if isinstance(kind, str) else kind
        end = _time.monotonic() + timeout
        while True:
            while self.inbox:
                m = self.inbox.pop(0)  # messages before the match are dropped, later kept
                if m.get_type() in kinds and (cond is None or cond(m)):  # type: ignore[attr-defined]
                    return m
            if _time.monotonic() >= end:
                return None
            if tick is not None:
                tick()
            self.inbox = self.poll()

    def collect(self, seconds: float, tick=None) -> list[object]:  # type: ignore[no-untyped-def]
        import time as _time

        end = _time.monotonic() + seconds
        out, self.inbox = self.inbox, []
        while _time.monotonic() < end:
            if tick is not None:
                tick()
            out += self.poll()
        return out

    def close(self) -> None:
        self.sock.close()
