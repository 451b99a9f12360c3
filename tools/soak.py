#!/usr/bin/env python3
"""Soak: a long lockstep flight with random targets every simulated second.

Starts the simulator (``--lockstep --stand --tlog``) and the flight controller (``--lockstep``,
a generated scenario with a random attitude target every second of simulation time) on free
loopback ports, plays a ground station (HEARTBEAT at 1 Hz, counts everything the FC sends to
it), samples both processes' RSS with psutil, and at the end checks:

- no crash: the FC exits 0 at the end of the scenario, the simulator exits 0 on SIGTERM;
- no memory growth: RSS after the warm-up vs at the end (each process), within ``--rss-slack``;
- no tlog record lost, counted:
  * every packet the FC decoded (its own counters, printed at exit) is in its tlog;
  * every packet the FC sent is in its tlog: HIL_ACTUATOR_CONTROLS and the simulator's
    HEARTBEATs are counted by the simulator's own tlog, everything else by the ground station;
  * every packet the simulator sent before the FC stopped is in the FC's tlog;
- lockstep: simulation periods == commands applied (no drift).

Usage: ``python tools/soak.py --duration 600 --seed 1 --out soak_out [--json]``.
Exit 0 when every check passes, 1 when one fails, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import struct
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from protocol.mavlink import split_v2_packets  # noqa: E402
from protocol.tlog import read_tlog  # noqa: E402
from tools.procs import free_udp_port, spawn, stop  # noqa: E402

FC_ID = (1, 1)
SIM_ID = (1, 51)
GCS_ID = (255, 190)
HEARTBEAT_ID = 0
HIL_ACTUATOR_CONTROLS_ID = 93
ATTITUDE_ID = 30


def write_scenario(path: Path, duration_s: float, rng: np.random.Generator) -> int:
    """A scenario with a random target (roll, pitch in +-40 deg, any yaw) every second."""
    lines = [
        'name = "soak"',
        'description = "random attitude targets every second"',
        "thrust = 0.52",
        "settle_s = 1.0",
        "",
        "[[event]]",
        "t = 0.2",
        "arm = true",
    ]
    n = 0
    for t in range(1, int(duration_s)):
        r, p = rng.uniform(-40.0, 40.0, 2)
        y = rng.uniform(-180.0, 180.0)
        lines += ["", "[[event]]", f"t = {t:.1f}", f"euler_deg = [{r:.2f}, {p:.2f}, {y:.2f}]"]
        n += 1
    path.write_text("\n".join(lines) + "\n")
    return n


class GroundStation(threading.Thread):
    """Binds the FC's ground-station target port, sends a HEARTBEAT at 1 Hz, counts by ID."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        from pymavlink.dialects.v20 import common as mavlink

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, srcSystem=GCS_ID[0], srcComponent=GCS_ID[1])
        self.hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )
        self.peer: tuple[str, int] | None = None
        self.received: dict[int, int] = {}
        self.sent = 0
        self.sim_time_ms = 0
        # stop talking shortly before the FC's scenario ends, so that all it sent is received
        self.stop_at_ms = 2**63
        self.running = True

    def run(self) -> None:
        next_hb = 0.0
        while self.running:
            now = time.monotonic()
            if self.peer is not None and now >= next_hb and self.sim_time_ms < self.stop_at_ms:
                self.sock.sendto(self.hb.pack(self.mav), self.peer)
                self.mav.seq = (self.mav.seq + 1) % 256
                self.sent += 1
                next_hb = now + 1.0
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                continue
            self._count(data)
            self.peer = addr
            # drain without blocking
            self.sock.setblocking(False)
            try:
                while True:
                    data, addr = self.sock.recvfrom(65535)
                    self._count(data)
            except (BlockingIOError, OSError):
                pass
            finally:
                self.sock.settimeout(0.05)

    def _count(self, data: bytes) -> None:
        # the FC sends a control period's packets in one datagram: count each
        for msg_id, i in split_v2_packets(data):
            self.received[msg_id] = self.received.get(msg_id, 0) + 1
            if msg_id == ATTITUDE_ID:
                payload = data[i + 10 : i + 10 + data[i + 1]] + bytes(4)
                self.sim_time_ms = struct.unpack_from("<I", payload)[0]

    def close(self) -> None:
        self.running = False
        self.join(2.0)
        self.sock.close()


@dataclass
class Sample:
    wall_s: float
    sim_s: float
    rss_fc_mib: float
    rss_sim_mib: float


@dataclass
class SoakResult:
    duration_sim_s: float
    wall_s: float
    targets: int
    fc_exit: int | None
    sim_exit: int | None
    rss_fc_warm_mib: float
    rss_fc_end_mib: float
    rss_sim_warm_mib: float
    rss_sim_end_mib: float
    fc_summary: str
    sim_summary: str
    counts: dict[str, int] = field(default_factory=dict)
    checks: dict[str, bool] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(self.checks.values()) and not self.problems


def _rss_mib(p: psutil.Process) -> float:
    try:
        return float(p.memory_info().rss) / (1 << 20)
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return float("nan")


def _by_identity(path: Path) -> tuple[dict[tuple[int, int, str], int], int, bool]:
    """Records per (sysid, compid, type), the last stamp (us) and whether the file is clean."""
    data = read_tlog(path)
    out: dict[tuple[int, int, str], int] = {}
    last = 0
    for name, arr in data.messages.items():
        sys_ids = arr.sysid.astype(np.int64) * 256 + arr.compid.astype(np.int64)
        ids, counts = np.unique(sys_ids, return_counts=True)
        for i, c in zip(ids.tolist(), counts.tolist(), strict=True):
            out[(i // 256, i % 256, name)] = c
        if len(arr):
            last = max(last, int(arr.timestamp_us.max()))
    return out, last, data.stats.clean


def _sim_sent_before(path: Path, t_us: int) -> int:
    data = read_tlog(path)
    n = 0
    for arr in data.messages.values():
        mine = (arr.sysid == SIM_ID[0]) & (arr.compid == SIM_ID[1])
        n += int(np.count_nonzero(mine & (arr.timestamp_us <= t_us)))
    return n


def _total(counts: dict[tuple[int, int, str], int], ident: tuple[int, int],
           name: str | None = None) -> int:
    return sum(c for (s, k, n), c in counts.items()
               if (s, k) == ident and (name is None or n == name))


def run_soak(duration_s: float, seed: int, out: Path, warmup_s: float | None = None,
             rss_slack_mib: float = 4.0, progress: bool = False) -> SoakResult:
    """Fly the soak and check it (see the module docstring). Processes are always stopped."""
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    scen = out / "soak.toml"
    n_targets = write_scenario(scen, duration_s, rng)
    warm = warmup_s if warmup_s is not None else max(5.0, 0.1 * duration_s)
    sim_port, gcs_port = free_udp_port(), free_udp_port()
    fc_tlog, sim_tlog = out / "fc.tlog", out / "sim.tlog"
    gcs = GroundStation(gcs_port)
    gcs.stop_at_ms = int((duration_s - 2.0) * 1000)
    gcs.start()
    sim = fc = None
    samples: list[Sample] = []
    t0 = time.monotonic()
    try:
        sim = spawn(["-m", "sitl", "--link", f"udpin:127.0.0.1:{sim_port}", "--lockstep",
                      "--stand", "--tlog", str(sim_tlog), "--tlog-wall-clock", "--seed",
                      str(seed)], out / "sim.log")
        time.sleep(0.3)
        fc = spawn(["-m", "fc", "--sim", f"udpout:127.0.0.1:{sim_port}", "--lockstep",
                     "--gcs", f"{gcs_port}:0", "--tlog", str(fc_tlog), "--params", "none",
                     # wall-clock stamps: the checks compare the two processes' logs by time
                     "--tlog-wall-clock", "--scenario", str(scen)], out / "fc.log")
        p_fc, p_sim = psutil.Process(fc.pid), psutil.Process(sim.pid)
        limit = 120.0 + 2.0 * duration_s
        next_print = 0.0
        while fc.poll() is None and sim.poll() is None:
            if time.monotonic() - t0 > limit:
                break
            samples.append(Sample(time.monotonic() - t0, gcs.sim_time_ms / 1000.0,
                                  _rss_mib(p_fc), _rss_mib(p_sim)))
            if progress and time.monotonic() > next_print:
                s = samples[-1]
                print(f"soak: sim {s.sim_s:7.1f} s  wall {s.wall_s:6.1f} s  rss fc "
                      f"{s.rss_fc_mib:.1f} MiB sim {s.rss_sim_mib:.1f} MiB", file=sys.stderr)
                next_print = time.monotonic() + 10.0
            time.sleep(0.5)
        fc_exit = fc.poll()
        problems_timeout = fc_exit is None
        if fc_exit is None:
            fc_exit = stop(fc)
        time.sleep(0.3)  # let the ground station drain what the FC sent last
        sim_alive = sim.poll() is None
        sim_exit = stop(sim)
    finally:
        stop(fc)
        stop(sim)
        gcs.close()
    wall = time.monotonic() - t0
    fc_log = (out / "fc.log").read_text(errors="replace")
    sim_log = (out / "sim.log").read_text(errors="replace")
    fc_summary = next((ln for ln in fc_log.splitlines() if "control steps" in ln), "")
    sim_summary = next((ln for ln in sim_log.splitlines() if "periods" in ln), "")
    warm_s = [s for s in samples if s.sim_s >= warm]
    first = warm_s[0] if warm_s else (samples[0] if samples else Sample(0, 0, 0, 0))
    last = samples[-1] if samples else first
    res = SoakResult(duration_s, wall, n_targets, fc_exit, sim_exit, first.rss_fc_mib,
                     last.rss_fc_mib, first.rss_sim_mib, last.rss_sim_mib, fc_summary,
                     sim_summary)
    if problems_timeout:
        res.problems.append("the FC did not finish the scenario in time")
    if not sim_alive:
        res.problems.append("the simulator exited before it was told to")
    res.checks["fc exit 0"] = fc_exit == 0
    res.checks["sim exit 0"] = sim_exit == 0
    res.checks["fc rss flat"] = last.rss_fc_mib - first.rss_fc_mib <= rss_slack_mib
    res.checks["sim rss flat"] = last.rss_sim_mib - first.rss_sim_mib <= rss_slack_mib
    try:
        fc_counts, fc_last_us, fc_clean = _by_identity(fc_tlog)
        sim_counts, _sim_last, sim_clean = _by_identity(sim_tlog)
        sim_sent_before_fc_end = _sim_sent_before(sim_tlog, fc_last_us)
    except Exception as exc:  # report, do not crash the tool
        res.problems.append(f"cannot read the tlogs: {exc}")
        return res
    m = re.search(r"(\d+) control steps, sim packets ok (\d+) bad (\d+), gcs packets ok (\d+) "
                  r"bad (\d+)", fc_summary)
    ms = re.search(r"(\d+) periods .*?packets in (\d+) \(bad (\d+), foreign (\d+)\), out (\d+); "
                   r"commands applied (\d+).*?resends (\d+)", sim_summary)
    if m is None or ms is None:
        res.problems.append("missing exit summary line(s)")
        return res
    steps, fc_sim_ok, fc_sim_bad, fc_gcs_ok, fc_gcs_bad = (int(x) for x in m.groups())
    periods, sim_in, sim_bad, sim_foreign, sim_out, applied, resends = (
        int(x) for x in ms.groups()
    )
    fc_rx_sim = _total(fc_counts, SIM_ID)
    fc_rx_gcs = _total(fc_counts, GCS_ID)
    fc_tx = _total(fc_counts, FC_ID)
    fc_tx_hb = _total(fc_counts, FC_ID, "HEARTBEAT")
    sim_rx_fc = _total(sim_counts, FC_ID)
    sim_rx_hb = _total(sim_counts, FC_ID, "HEARTBEAT")
    gcs_rx = sum(gcs.received.values())
    gcs_rx_hb = gcs.received.get(HEARTBEAT_ID, 0)
    res.counts = {
        "fc_control_steps": steps,
        "fc_tlog_records": sum(fc_counts.values()),
        "fc_decoded_from_sim": fc_sim_ok,
        "fc_tlog_from_sim": fc_rx_sim,
        "fc_decoded_from_gcs": fc_gcs_ok,
        "fc_tlog_from_gcs": fc_rx_gcs,
        "gcs_sent": gcs.sent,
        "fc_tlog_sent": fc_tx,
        "sim_tlog_from_fc": sim_rx_fc,
        "sim_decoded": sim_in,
        "gcs_received": gcs_rx,
        "sim_tlog_sent_before_fc_end": sim_sent_before_fc_end,
        "sim_periods": periods,
        "sim_commands_applied": applied,
        "sim_resends": resends,
        "bad_packets": fc_sim_bad + fc_gcs_bad + sim_bad,
        "sim_foreign": sim_foreign,
        "sim_out": sim_out,
    }
    res.checks["tlogs clean"] = fc_clean and sim_clean
    res.checks["fc decoded from sim == tlog"] = fc_sim_ok == fc_rx_sim
    res.checks["fc decoded from gcs == tlog == gcs sent"] = fc_gcs_ok == fc_rx_gcs == gcs.sent
    res.checks["fc sent (tlog) == sim got + gcs got"] = fc_tx == sim_rx_fc + gcs_rx
    res.checks["fc heartbeats (tlog) == sim got + gcs got"] = fc_tx_hb == sim_rx_hb + gcs_rx_hb
    res.checks["sim decoded == sim tlog from fc"] = sim_in == sim_rx_fc
    # what the simulator sent while the FC still listened (a few may be in flight at its exit)
    # (records stamped around the FC's exit by two processes' clocks: a few either way)
    res.checks["sim sent (before fc end) in fc tlog"] = abs(sim_sent_before_fc_end - fc_rx_sim) <= 3
    res.checks["no bad packets"] = fc_sim_bad + fc_gcs_bad + sim_bad == 0
    res.checks["lockstep: periods == commands applied"] = periods == applied
    res.checks["flew the whole duration"] = periods * 0.002 >= duration_s - 0.01
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Lockstep soak: random targets, RSS and tlog checks.")
    p.add_argument("--duration", type=float, default=600.0, help="simulated seconds (default 600)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, default=ROOT / "logs" / "soak")
    p.add_argument("--warmup", type=float, default=None, help="simulated s before the RSS baseline")
    p.add_argument("--rss-slack", type=float, default=4.0, help="allowed RSS growth, MiB")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    args = p.parse_args(argv)
    if not (args.duration >= 3.0):
        print("soak: --duration must be >= 3 s", file=sys.stderr)
        return 2
    res = run_soak(args.duration, args.seed, args.out, args.warmup, args.rss_slack,
                   progress=not args.json)
    d: dict[str, Any] = asdict(res)
    d["ok"] = res.ok
    if args.json:
        print(json.dumps(d, indent=1))
    else:
        print(f"soak: {res.duration_sim_s:g} s simulated in {res.wall_s:.1f} s wall, "
              f"{res.targets} targets")
        print(f"  rss fc {res.rss_fc_warm_mib:.1f} -> {res.rss_fc_end_mib:.1f} MiB, "
              f"sim {res.rss_sim_warm_mib:.1f} -> {res.rss_sim_end_mib:.1f} MiB")
        for k, v in res.counts.items():
            print(f"  {k}: {v}")
        for k, ok in res.checks.items():
            print(f"  [{'ok' if ok else 'FAIL'}] {k}")
        for prob in res.problems:
            print(f"  problem: {prob}")
    return 0 if res.ok else 1


if __name__ == "__main__":
    sys.exit(main())
