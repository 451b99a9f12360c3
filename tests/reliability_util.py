"""Shared helpers of the reliability tests: processes, summaries, scenarios, socket checks."""

from __future__ import annotations

import math
import re
import socket
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from tests.sitl_pair import free_udp_port, spawn, stop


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
