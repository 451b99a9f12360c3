#!/usr/bin/env python3
"""Real PX4 v1.16.1 SITL in our simulator: lockstep speed from outside, and determinism.

Each run starts our simulator (``python -m sitl --px4``, lockstep) and PX4 (none_iris,
instance ``--instance``, its working directory in a temporary folder), lets EKF2 settle for
``--arm-after`` s of simulated time, then flies a scenario file (the default demo's format:
``[[event]]`` with ``t``, ``arm``, ``euler_deg``; ``thrust``) through OFFBOARD attitude
setpoints from a pymavlink ground station on PX4's ground-station port (UDP 18570 + N), the
event times counted in PX4's own clock (ATTITUDE_QUATERNION ``time_boot_ms``).

Reports per run:
- ``speed``: simulated time over wall time of the ATTITUDE_QUATERNION the ground station
  receives, from arming to the end (the issue's target: >= 5x);
- ``sim_speed``: the simulator's own figure over the whole run (from PX4's connection);
and across runs (determinism), on the samples with equal simulation time stamps:
- ``truth_max_deg``: largest angle between the true attitudes (the simulator's
  HIL_STATE_QUATERNION, from its .tlog) of run 1 and run k;
- ``controls_first_diff_s``: first simulation time at which PX4's HIL_ACTUATOR_CONTROLS differ
  between the runs (None: identical all along);
- ``arm_s``: when the armed flag reached the simulator, each run.
With ``--no-arm`` PX4 is never armed: the sensor stream is then the same in every run, so any
difference in PX4's actuator messages (disarmed: all zero) or its estimate comes from PX4
itself (``estimate_max_deg``: largest angle between PX4's ATTITUDE_QUATERNION of equal
``time_boot_ms``).

    .venv/bin/python tools/bench_px4.py [--runs 2] [--stand] [--scenario scenarios/default.toml]
        [--instance 5] [--build DIR] [--no-arm] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import socket
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from geometry.quaternion import from_euler  # noqa: E402
from protocol.tlog import read_tlog  # noqa: E402
from tests.px4_util import Gcs, px4_build_dir, px4_in_our_simulator, why_no_px4  # noqa: E402


def _events(path: Path) -> tuple[float, list[dict]]:
    with path.open("rb") as f:
        data = tomllib.load(f)
    return float(data.get("thrust", 0.52)), sorted(data.get("event", []), key=lambda e: e["t"])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(np.sum(a * b, axis=1))
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))


def one_run(k: int, args: argparse.Namespace, work: Path) -> dict:
    wd = work / f"run{k}"
    tlog = wd / "sim.tlog"
    thrust, events = _events(Path(args.scenario))
    sim_args = (["--stand"] if args.stand else []) + ["--tlog", str(tlog), "--seed",
                                                       str(args.seed)]
    end_s = args.arm_after + (events[-1]["t"] if events else 0.0) + args.settle
    wall0 = time.monotonic()
    extra = {"SDLOG_MODE": -1} if args.no_px4_log else None
    with px4_in_our_simulator(args.instance, wd, *sim_args, extra_params=extra) as (_sim, px4):
        gcs = Gcs(args.instance).start()
        try:
            gcs.wait_heartbeat(60)
            gcs.wait_sim_time(args.arm_after, 120)
            t0 = gcs.sim_time_s()
            if not args.no_arm:
                gcs.arm_offboard(thrust)
                t0 = gcs.sim_time_s()
                for ev in events:
                    gcs.wait_sim_time(t0 + ev["t"], 120)
                    if "euler_deg" in ev:
                        r, p, y = (math.radians(a) for a in ev["euler_deg"])
                        gcs.set_attitude_setpoint(from_euler(r, p, y),
                                                  float(ev.get("thrust", thrust)))
            gcs.wait_sim_time(end_s if not args.no_arm else args.arm_after + args.settle, 300)
            speed = gcs.speed(after_s=t0)
        finally:
            gcs.close()
        pid = px4.proc.pid if px4.proc is not None else None
        px4_cpu = _cpu_s(pid)
    wall = time.monotonic() - wall0
    (wd / "estimate.json").write_text(json.dumps(gcs.attitudes))
    text = (wd / "sim.log").read_text(errors="replace")
    m = re.search(r"simulated in [0-9.]+ s wall \(([0-9.]+)x", text)
    cpu = re.search(r"simulator CPU ([0-9.]+) s", text)
    arm = re.search(r"PX4 armed at t=([0-9.]+) s", text)
    timeouts = re.search(r"(\d+) lockstep timeouts", text)
    return {
        "run": k, "speed": round(speed, 2), "sim_speed": float(m.group(1)) if m else None,
        "arm_s": float(arm.group(1)) if arm else None, "wall_s": round(wall, 1),
        "lockstep_timeouts": int(timeouts.group(1)) if timeouts else None,
        "sim_cpu_s": float(cpu.group(1)) if cpu else None, "px4_cpu_s": px4_cpu,
        "tlog": str(tlog), "estimate": gcs.attitudes,
    }


def _cpu_s(pid: int | None) -> float | None:
    """CPU time (user + system, all threads) of a running process so far, s."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return round((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), 2)


class Gate:
    """The driver's end of the simulator's simulation-time gate (``--px4-gate``)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.5)
        self.addr = ("127.0.0.1", port)
        self.t_us = -1

    def wait_held(self, timeout_s: float = 60.0, hello: bool = True) -> int:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if hello:
                self.sock.sendto(b"HELLO", self.addr)
            try:
                data, _ = self.sock.recvfrom(256)
            except (TimeoutError, ConnectionRefusedError):
                continue
            w = data.decode().split()
            if w[:1] == ["AT"]:
                self.t_us = int(w[1])
                return self.t_us
        raise TimeoutError("the simulator's gate did not answer")

    def go(self, t_us: int) -> int:
        self.sock.sendto(f"GO {t_us}".encode(), self.addr)
        return self.wait_held(120.0, hello=False)

    def close(self) -> None:
        self.sock.close()


def gated_run(k: int, args: argparse.Namespace, work: Path) -> dict:
    """The scenario with every ground-station message sent while the simulation is held at a
    0.1-s grid of simulated time (the gate), so each reaches PX4 at the same simulated time in
    every run."""
    wd = work / f"run{k}"
    tlog = wd / "sim.tlog"
    thrust, events = _events(Path(args.scenario))
    port = 4760 + args.instance
    step_us = 100_000
    sim_args = (["--stand"] if args.stand else []) + [
        "--tlog", str(tlog), "--seed", str(args.seed), "--px4-gate", str(port),
        "--px4-gate-at", str(args.gate_at)]
    arm_us = int(args.arm_after * 1e6)
    plan: dict[int, list] = {}
    for ev in events:
        t = arm_us + int(round(ev["t"] * 10)) * step_us
        if "euler_deg" in ev:
            plan.setdefault(t, []).append(ev)
    end_us = arm_us + int(round(((events[-1]["t"] if events else 0) + args.settle) * 10)) \
        * step_us
    wall0 = time.monotonic()
    startup = None
    with px4_in_our_simulator(args.instance, wd, *sim_args) as (_sim, px4):
        gate = Gate(port)
        gcs = Gcs(args.instance, auto_send=False).start()
        try:
            t = gate.wait_held()
            try:
                px4.wait_for("Startup script returned successfully", 20.0)
                startup = "finished while held"
            except Exception:
                startup = "did not finish while held"
            t = (t // step_us + 1) * step_us
            t = gate.go(t)
            while t < end_us:
                if t >= arm_us - 1_000_000 and not args.no_arm:
                    if gcs._setpoint is None:
                        gcs.set_attitude_setpoint((1.0, 0.0, 0.0, 0.0), thrust)
                    if t == arm_us - 500_000:
                        gcs.command_once(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
                    if t == arm_us:
                        gcs.command_once(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                    for ev in plan.get(t, []):
                        r, p, y = (math.radians(a) for a in ev["euler_deg"])
                        gcs.set_attitude_setpoint(from_euler(r, p, y),
                                                  float(ev.get("thrust", thrust)))
                gcs.send_now()
                time.sleep(args.gate_wall)  # PX4's mavlink receiver takes them meanwhile
                t = gate.go(t + step_us)
        finally:
            gcs.close()
            gate.close()
    wall = time.monotonic() - wall0
    text = (wd / "sim.log").read_text(errors="replace")
    arm = re.search(r"PX4 armed at t=([0-9.]+) s", text)
    return {"run": k, "speed": None, "sim_speed": None, "startup": startup,
            "arm_s": float(arm.group(1)) if arm else None, "wall_s": round(wall, 1),
            "lockstep_timeouts": None, "tlog": str(tlog), "estimate": gcs.attitudes}


def _series(tlog: str) -> tuple[dict[int, np.ndarray], dict[int, tuple]]:
    d = read_tlog(tlog, ["HIL_STATE_QUATERNION", "HIL_ACTUATOR_CONTROLS"])
    h = d["HIL_STATE_QUATERNION"]
    truth = dict(zip(np.asarray(h.fields["time_usec"]).tolist(),
                     np.asarray(h.fields["attitude_quaternion"], dtype=float), strict=True))
    a = d.get("HIL_ACTUATOR_CONTROLS")
    acts: dict[int, tuple] = {}
    if a is not None:
        for t, c, md in zip(np.asarray(a.fields["time_usec"]).tolist(),
                            np.asarray(a.fields["controls"], dtype=float),
                            np.asarray(a.fields["mode"]).tolist(), strict=True):
            acts.setdefault(int(t), (tuple(c[:4].tolist()), int(md)))
    return truth, acts


def compare(r1: dict, rk: dict) -> dict:
    t1, a1 = _series(r1["tlog"])
    tk, ak = _series(rk["tlog"])
    common = sorted(set(t1) & set(tk))
    q1 = np.array([t1[t] for t in common])
    qk = np.array([tk[t] for t in common])
    ang = _angle_deg(q1, qk) if common else np.zeros(0)
    # the same, with run k shifted so that both arm at the same time (on the 4-ms grid)
    shift = 0
    if r1["arm_s"] is not None and rk["arm_s"] is not None:
        shift = int(round((rk["arm_s"] - r1["arm_s"]) / 0.004)) * 4000
    arm_us = int((r1["arm_s"] or 0.0) * 1e6)
    aligned = [t for t in sorted(t1) if t >= arm_us and t + shift in tk]
    al = _angle_deg(np.array([t1[t] for t in aligned]), np.array([tk[t + shift]
                                                                   for t in aligned])) \
        if aligned else np.zeros(1)
    first = None
    for t in sorted(set(a1) & set(ak)):
        if a1[t] != ak[t]:
            first = t / 1e6
            break
    # PX4 streams ATTITUDE_QUATERNION at 50 Hz of its clock from a thread of its own, so the
    # stamps of two runs need not match (nor even share a phase): run 1's estimate is
    # interpolated (normalized linear, between samples 20 ms apart) at run k's stamps
    e1 = sorted(r1["estimate"])
    t1s = np.array([t for t, _ in e1], dtype=float)
    q1s = np.array([q for _, q in e1], dtype=float)
    pairs = []
    for t, q in sorted(rk["estimate"]):
        i = int(np.searchsorted(t1s, t))
        if 0 < i < len(t1s) and t1s[i] - t1s[i - 1] <= 40:
            a = (t - t1s[i - 1]) / (t1s[i] - t1s[i - 1])
            qa, qb = q1s[i - 1], q1s[i]
            if np.dot(qa, qb) < 0:
                qb = -qb
            qi = (1 - a) * qa + a * qb
            pairs.append((qi / np.linalg.norm(qi), np.asarray(q, dtype=float)))
    ce = pairs
    est = _angle_deg(np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])) \
        if pairs else np.zeros(1)
    return {"runs": f"1-{rk['run']}", "truth_samples": len(common),
            "truth_max_deg": round(float(ang.max()) if len(ang) else 0.0, 4),
            "aligned_on_arm_max_deg": round(float(al.max()), 4),
            "aligned_on_arm_rms_deg": round(float(np.sqrt(np.mean(al**2))), 4),
            "arm_shift_s": shift / 1e6,
            "controls_compared": len(set(a1) & set(ak)), "controls_first_diff_s": first,
            "estimate_samples": len(ce), "estimate_max_deg": round(float(est.max()), 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--instance", type=int, default=5)
    ap.add_argument("--stand", action="store_true", help="test stand (default: free flight)")
    ap.add_argument("--scenario", default=str(REPO / "scenarios" / "default.toml"))
    ap.add_argument("--arm-after", type=float, default=10.0,
                    help="simulated seconds for EKF2 to settle before arming (default 10)")
    ap.add_argument("--settle", type=float, default=2.5,
                    help="simulated seconds after the last event (default 2.5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-arm", action="store_true",
                    help="never arm: PX4's own determinism on an identical sensor stream")
    ap.add_argument("--gated", action="store_true",
                    help="send every ground-station message while the simulation is held by "
                         "its gate (--px4-gate), on a 0.1-s grid of simulated time")
    ap.add_argument("--gate-at", type=float, default=0.2,
                    help="--gated: the first hold, s of simulated time (PX4 finishes its "
                         "start-up script while held there; default 0.2)")
    ap.add_argument("--gate-wall", type=float, default=0.05,
                    help="--gated: wall-clock wait at each hold after sending, s (default 0.05)")
    ap.add_argument("--no-px4-log", action="store_true",
                    help="SDLOG_MODE -1: PX4's logger off (it is a lockstep component)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the runs' files here")
    args = ap.parse_args()
    if px4_build_dir() is None:
        print(f"bench_px4: {why_no_px4()}", file=sys.stderr)
        return 2
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_px4_"))
    run = gated_run if args.gated else one_run
    runs = [run(k + 1, args, work) for k in range(args.runs)]
    comps = [compare(runs[0], r) for r in runs[1:]]
    out = {"runs": [{k: v for k, v in r.items() if k != "estimate"} for r in runs],
           "determinism": comps}
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for r in out["runs"]:
            if r.get("startup"):
                print(f"run {r['run']}: gated; PX4's start-up script {r['startup']}")
                print(f"run {r['run']}: armed at {r['arm_s']} s, wall {r['wall_s']} s")
                continue
            print(f"run {r['run']}: speed {r['speed']}x from outside (simulator's own "
                  f"{r['sim_speed']}x), armed at {r['arm_s']} s, wall {r['wall_s']} s, "
                  f"{r['lockstep_timeouts']} lockstep timeouts; CPU: simulator "
                  f"{r['sim_cpu_s']} s, PX4 {r['px4_cpu_s']} s")
        for c in comps:
            print(f"runs {c['runs']}: true attitude max difference {c['truth_max_deg']} deg "
                  f"over {c['truth_samples']} samples; aligned on arming (shift "
                  f"{c['arm_shift_s']} s) max {c['aligned_on_arm_max_deg']} deg, rms "
                  f"{c['aligned_on_arm_rms_deg']} deg; PX4's controls first differ at "
                  f"{c['controls_first_diff_s']} s ({c['controls_compared']} compared); "
                  f"estimate max difference {c['estimate_max_deg']} deg over "
                  f"{c['estimate_samples']} samples")
    return 0


if __name__ == "__main__":
    sys.exit(main())
