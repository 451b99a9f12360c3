"""Start the real simulator and flight-controller processes on free loopback ports (tests)."""

from __future__ import annotations

import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from tools.procs import ROOT, free_udp_port, spawn, stop

__all__ = ["ROOT", "SitlPair", "free_udp_port", "spawn", "stop", "wait_for"]



@dataclass
class SitlPair:
    tmp: Path
    lockstep: bool = False
    stand: bool = True
    sim_args: list[str] = field(default_factory=list)
    fc_args: list[str] = field(default_factory=list)
    sim_port: int = 0
    gcs_port: int = 0
    sim: subprocess.Popen[bytes] | None = None
    fc: subprocess.Popen[bytes] | None = None
    tlog: Path | None = None

    def start_sim(self) -> None:
        if not self.sim_port:
            self.sim_port = free_udp_port()
        argv = ["-m", "sitl", "--link", f"udpin:127.0.0.1:{self.sim_port}", "--quiet"]
        if self.lockstep:
            argv.append("--lockstep")
        if self.stand:
            argv.append("--stand")
        self.sim = spawn(argv + self.sim_args, self.tmp / "sim.log")

    def start_fc(self) -> None:
        if not self.gcs_port:
            self.gcs_port = free_udp_port()
        self.tlog = self.tmp / "fc.tlog"
        argv = ["-m", "fc", "--sim", f"udpout:127.0.0.1:{self.sim_port}",
                "--gcs", f"{self.gcs_port}:0", "--tlog", str(self.tlog),
                "--params", str(self.tmp / "fc.parm")]
        if self.lockstep:
            argv.append("--lockstep")
        self.fc = spawn(argv + self.fc_args, self.tmp / "fc.log")

    def start(self) -> SitlPair:
        self.start_sim()
        self.start_fc()
        return self

    def stop(self) -> None:
        stop(self.fc)
        stop(self.sim)

    def logs(self) -> str:
        out = []
        for name in ("sim.log", "fc.log"):
            p = self.tmp / name
            if p.exists():
                out.append(f"--- {name}\n" + p.read_text(errors="replace")[-3000:])
        return "\n".join(out)


def wait_for(predicate, timeout: float, step: float = 0.02) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return False
