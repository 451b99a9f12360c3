#!/usr/bin/env python3
"""The benchmark suite: every speed figure of the project, each against a baseline of the same run.

    .venv/bin/python tools/bench.py            # full run (a few minutes)
    .venv/bin/python tools/bench.py --quick    # CI smoke run (well under a minute)
    .venv/bin/python tools/bench.py --json     # the same figures as JSON on stdout

What is measured (the figure / its baseline, measured in this run):

a. law + mixer: one SLERP attitude-law update plus one mixer mix, us per step
   (``tools/bench_law.py``) / the 1 ms budget of a 1 kHz loop (the ratio is its share);
b. single-vehicle physics steps/s (``sitl.dynamics.step`` via ``tools/bench_sim.py``) /
   RotorPy's ``Multirotor.step`` on its Hummingbird quad (optional ``bench`` extra; when it is
   not installed the row says so and why), and the naive-numpy model of ``bench_sim``;
c. batch vehicle-steps/s of ``sitl.batch.step_batch`` at N = 1, 10, 100, 1000, 10000 / a Python
   loop of single-vehicle steps over the same vehicles;
d. lockstep real-time factor of the two real processes (``python -m sitl --lockstep --stand``
   and ``python -m fc --lockstep --scenario scenarios/default.toml``, ground-station link and
   tlog on): simulated seconds / wall seconds after the link is up, and simulated seconds /
   CPU seconds (user + system of both processes; robust on a loaded machine) / real time (1.0);
e. tlog read throughput of ``protocol.tlog.read_tlog`` / pymavlink's ``recv_match`` loop
   (``tools/bench_tlog.py``);
f. batched slerp over 1,000,000 quaternion pairs (``geometry.quaternion_batch.slerp``) /
   ``scipy.spatial.transform.Slerp`` on the same pairs (values checked to agree to 1e-12, as
   rotations).

Prints a markdown table with the machine and the command; ``--json`` prints a JSON document
instead (the table then goes to stderr). Exit 0 when every figure was measured, 1 otherwise.
No assertion on speed: targets are reported as met or not.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import re
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from protocol.mavlink import split_v2_packets  # noqa: E402
from tools.procs import free_udp_port, spawn, stop  # noqa: E402

BATCH_SIZES = (1, 10, 100, 1000, 10000)
CONTROL_RATE_HZ = 500.0
RTF_TARGET = 20.0
SLERP_PAIRS = 1_000_000
SLERP_QUICK_PAIRS = 100_000  # --quick (the suite's smoke run)
SLERP_TOL = 1e-12
ATTITUDE_ID = 30


@dataclass
class Figure:
    """One row of the table: ``value`` against ``baseline_value`` of the same run.

    ``ratio`` is ``value / baseline_value`` for costs and rates alike (the row says which way is
    better). ``error`` is set (and the numbers may be NaN) when the figure could not be measured.
    """

    key: str
    what: str
    value: float
    unit: str
    baseline: str
    baseline_value: float
    ratio: float
    note: str = ""
    error: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def _load_tool(name: str) -> ModuleType:
    """Import ``tools/NAME.py`` (tools/ is not a package) as a module."""
    spec = importlib.util.spec_from_file_location(f"tools_{name}", TOOLS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses and pickling look the module up there
    spec.loader.exec_module(module)
    return module


def _run_tool(args: list[str], timeout: float) -> str:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=timeout, check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} exited {out.returncode}: {out.stderr[-400:]}")
    return out.stdout


def _num(text: str) -> float:
    return float(text.replace(",", ""))


def _failed(key: str, what: str, unit: str, baseline: str, exc: BaseException) -> Figure:
    nan = float("nan")
    return Figure(key, what, nan, unit, baseline, nan, nan, error=f"{type(exc).__name__}: {exc}")


# ----------------------------------------------------------------------------- machine


def machine_info() -> dict[str, str]:
    """CPU model, core count, load, OS and the versions that matter for the figures."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "os": f"{platform.system()} {platform.release()} {platform.machine()}",
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    from importlib import metadata

    for dist in ("scipy", "pymavlink", "rotorpy"):
        try:
            info[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            info[dist] = "not installed"
    try:
        info["load average"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        info["load average"] = "n/a"
    return info


# ----------------------------------------------------------------------------- (a) law


def bench_law(quick: bool) -> Figure:
    """``tools/bench_law.py`` in a subprocess; its tracking-step median against 1 ms."""
    what, unit, base = "law + mixer step (tracking)", "us", "1 kHz budget (1000 us)"
    try:
        out = _run_tool(["tools/bench_law.py", *(["--quick"] if quick else [])], 300)
        step = re.search(r"^\| law update \+ mixer mix \(the step[^|]*\| ([\d.,]+) \|", out, re.M)
        big = re.search(r"^\| law update \+ mixer mix \(large[^|]*\| ([\d.,]+) \|", out, re.M)
        call = re.search(r"^\| baseline: bare Python call loop[^|]*\| ([\d.,]+) \|", out, re.M)
        if step is None:
            raise RuntimeError("bench_law output has no step row")
        us = _num(step.group(1))
        extra: dict[str, Any] = {}
        note = f"{100 * us / 1000:.2f}% of a 1 kHz loop"
        if big is not None:
            extra["large_step_us"] = _num(big.group(1))
            note += f"; large steps (mixer desaturating) {extra['large_step_us']:.1f} us"
        if call is not None:
            extra["python_call_us"] = _num(call.group(1))
        return Figure("law_mixer", what, us, unit, base, 1000.0, us / 1000.0, note, extra=extra)
    except Exception as exc:  # a failing sub-benchmark must not hide the others
        return _failed("law_mixer", what, unit, base, exc)


# ----------------------------------------------------------------------------- (b, c) physics


def _rotorpy_rate(min_seconds: float, sim: ModuleType) -> float:
    """RotorPy ``Multirotor.step`` steps/s (Hummingbird params, hover, dt = 1 ms)."""
    from rotorpy.vehicles.hummingbird_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor

    w_hover = math.sqrt(quad_params["mass"] * 9.81 / (4 * quad_params["k_eta"]))
    s0 = {
        "x": np.array([0.0, 0.0, 10.0]), "v": np.zeros(3),
        "q": np.array([0.0, 0.0, 0.0, 1.0]),  # RotorPy is scalar last (x, y, z, w)
        "w": np.array([0.1, 0.2, 0.3]), "wind": np.zeros(3),
        "rotor_speeds": np.full(4, w_hover),
    }
    quad = Multirotor(quad_params, initial_state=s0)
    ctrl = {"cmd_motor_speeds": w_hover + np.array([0.0, 1.0, 0.0, -1.0])}
    box = [s0]

    def run(n: int = 20) -> None:
        s = box[0]
        for _ in range(n):
            s = quad.step(s, ctrl, sim.DT)
        box[0] = s

    rate: float = sim._rate(run, 20, min_seconds)
    return rate


def bench_physics(quick: bool) -> list[Figure]:
    """(b) single vehicle vs RotorPy and naive numpy; (c) batch vs loop at each N."""
    min_seconds = 0.05 if quick else 1.0
    figs: list[Figure] = []
    try:
        sim = _load_tool("bench_sim")
        from sitl.vehicle import default_vehicle

        v = default_vehicle()
    except Exception as exc:
        figs.append(_failed("physics_single", "physics steps/s", "steps/s", "RotorPy", exc))
        for n in BATCH_SIZES:
            figs.append(_failed(f"batch_{n}", f"batch N={n}", "vehicle-steps/s", "loop", exc))
        return figs
    what = f"single-vehicle physics ({v.name}, RK4, dt 1 ms)"
    try:
        sps, _fast, naive = sim.bench_single(v, min_seconds)
        extra: dict[str, Any] = {"naive_numpy_steps_per_s": naive, "x_naive_numpy": sps / naive,
                                 "x_real_time": sps * sim.DT}
        try:
            rp = _rotorpy_rate(min_seconds, sim)
            fig = Figure("physics_single", what, sps, "steps/s",
                         "RotorPy Multirotor.step (Hummingbird, solve_ivp RK45)", rp, sps / rp,
                         f"{sps / naive:.1f}x naive numpy ({naive:,.0f}/s)", extra=extra)
        except ImportError as exc:
            reason = (f"RotorPy not installed ({exc}); `pip install -e '.[bench]'` adds it; "
                      "baseline here: naive numpy per step")
            extra["rotorpy"] = reason
            fig = Figure("physics_single", what, sps, "steps/s", "naive numpy per step (RotorPy "
                         "not installed)", naive, sps / naive, reason, extra=extra)
        figs.append(fig)
    except Exception as exc:
        figs.append(_failed("physics_single", what, "steps/s", "RotorPy", exc))
    for n in BATCH_SIZES:
        w = f"batch step_batch, N = {n:,}"
        try:
            b, plain, loop = sim.bench_batch(v, n, min_seconds)
            figs.append(Figure(f"batch_{n}", w, b, "vehicle-steps/s",
                               "loop of single steps", loop, b / loop,
                               f"numpy path alone {plain:,.0f}/s ({b / plain:.2f}x)",
                               extra={"numpy_path_vehicle_steps_per_s": plain}))
        except Exception as exc:
            figs.append(_failed(f"batch_{n}", w, "vehicle-steps/s", "loop of single steps", exc))
    return figs


# ----------------------------------------------------------------------------- (d) lockstep


class GroundStation(threading.Thread):
    """Binds the FC's ground-station port, sends a 1 Hz HEARTBEAT back, and stamps every
    ATTITUDE (sim time ``time_boot_ms``) with the wall clock at reception."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        from pymavlink.dialects.v20 import common as mavlink

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.settimeout(0.05)
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        ).pack(mav)
        self.first: tuple[float, float] | None = None  # (wall s, sim s) of the first ATTITUDE
        self.last: tuple[float, float] | None = None
        self.packets = 0
        self.running = True

    def run(self) -> None:
        next_hb = 0.0
        peer = None
        while self.running:
            try:
                data, peer = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                data = b""
            now = time.perf_counter()
            if data:
                self.packets += 1
                # the FC sends a control period's packets in one datagram: look at each
                for msg_id, i in split_v2_packets(data):
                    if msg_id != ATTITUDE_ID:
                        continue
                    payload = data[i + 10:i + 10 + data[i + 1]] + bytes(4)
                    t_sim = struct.unpack_from("<I", payload)[0] / 1000.0
                    if t_sim > 0.0:
                        if self.first is None:
                            self.first = (now, t_sim)
                        self.last = (now, t_sim)
            if peer is not None and now >= next_hb:
                try:
                    self.sock.sendto(self.hb, peer)
                except OSError:
                    pass
                next_hb = now + 1.0

    def close(self) -> None:
        self.running = False
        self.join(2.0)
        self.sock.close()


def pair_commands(sim_port: int, gcs_port: int, tlog: Path, scenario: Path,
                  sim_prefix: list[str] | None = None,
                  fc_prefix: list[str] | None = None, *, can: str = "none",
                  fast: bool = False) -> tuple[list[str], list[str]]:
    """Arguments (after ``python``) of the lockstep simulator and flight controller.

    ``*_prefix`` replaces ``-m`` (e.g. ``["-m", "cProfile", "-o", FILE, "-m"]``). ``can``: a
    CAN spec for both (as ``tools/sitl_launch.py`` passes it: RawCommand and ESC nodes on, the
    FC logging frames next to the tlog), or ``none``. ``fast``: as the launcher's ``--fast``
    (one CPU each and a 500 us spin before each blocking wait); otherwise the polite default
    (no pinning, no spinning).
    """
    sim = [*(sim_prefix or ["-m"]), "sitl", "--lockstep", "--stand", "--quiet",
           "--link", f"udpin:127.0.0.1:{sim_port}"]
    fc = [*(fc_prefix or ["-m"]), "fc", "--lockstep", "--scenario", str(scenario),
          "--sim", f"udpout:127.0.0.1:{sim_port}", "--gcs", f"{gcs_port}:0",
          "--tlog", str(tlog), "--params", "none"]
    if can != "none":
        sim += ["--can", can, "--actuators", "mavlink"]
        fc += ["--can", can, "--can-log", str(tlog.with_suffix(".asc"))]
    spin = "500" if fast else "0"
    sim += ["--lockstep-spin-us", spin]
    fc += ["--lockstep-spin-us", spin]
    if fast and len(os.sched_getaffinity(0)) >= 2:
        # as tools/sitl_launch.py --fast does: one CPU each
        sim += ["--cpu", "0"]
        fc += ["--cpu", "1"]
    return sim, fc


def long_scenario(path: Path, seconds: float = 60.0) -> Path:
    """A lockstep benchmark flight: a random attitude target every simulated second."""
    rng = np.random.default_rng(7)
    lines = ['name = "bench"', "thrust = 0.52", "[[event]]", "t = 0.1", "arm = true"]
    t = 0.5
    while t < seconds:
        r, p, y = rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(-180, 180)
        lines += ["[[event]]", f"t = {t:.1f}", f"euler_deg = [{r:.1f}, {p:.1f}, {y:.1f}]"]
        t += 1.0
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class LockstepRun:
    sim_s: float
    wall_s: float
    cpu_s: float
    rtf_wall: float
    rtf_cpu: float
    fc_exit: int | None
    sim_exit: int | None
    cpu_fc_s: float
    cpu_sim_s: float


def lockstep_once(scenario: Path, workdir: Path, timeout_s: float = 120.0, *,
                  can: str = "none", fast: bool = False) -> LockstepRun:
    """Fly ``scenario`` once with both processes; measure from the link up to the FC's exit.
    ``can``, ``fast``: as :func:`pair_commands`."""
    import psutil

    sim_port, gcs_port = free_udp_port(), free_udp_port()
    gcs = GroundStation(gcs_port)
    gcs.start()
    sim_cmd, fc_cmd = pair_commands(sim_port, gcs_port, workdir / "fc.tlog", scenario,
                                    can=can, fast=fast)
    sim = fc = None
    samples: list[tuple[float, float, float, float]] = []  # (sim s, cpu fc, cpu sim, wall)
    try:
        sim = spawn(sim_cmd, workdir / "sim.log")
        time.sleep(0.3)
        fc = spawn(fc_cmd, workdir / "fc.log")
        p_fc, p_sim = psutil.Process(fc.pid), psutil.Process(sim.pid)
        t0 = time.perf_counter()
        while fc.poll() is None and time.perf_counter() - t0 < timeout_s:
            last = gcs.last
            if last is not None:
                try:
                    c_fc, c_sim = p_fc.cpu_times(), p_sim.cpu_times()
                except psutil.Error:
                    break
                samples.append((last[1], c_fc.user + c_fc.system, c_sim.user + c_sim.system,
                                time.perf_counter()))
            time.sleep(0.01)
        fc_exit = fc.poll()
        if fc_exit is None:
            raise RuntimeError(f"the flight controller did not finish within {timeout_s:.0f} s")
        sim_exit = stop(sim)
    finally:
        stop(fc)
        stop(sim)
        gcs.close()
    if gcs.first is None or gcs.last is None or len(samples) < 2:
        raise RuntimeError("no ATTITUDE reached the ground station: the link never came up")
    (w0, s0), (w1, s1) = gcs.first, gcs.last
    a, b = samples[0], samples[-1]
    cpu_fc, cpu_sim = b[1] - a[1], b[2] - a[2]
    cpu = cpu_fc + cpu_sim
    return LockstepRun(s1 - s0, w1 - w0, cpu, (s1 - s0) / (w1 - w0),
                       (b[0] - a[0]) / cpu if cpu > 0 else float("inf"), fc_exit, sim_exit,
                       cpu_fc, cpu_sim)


def bench_lockstep(quick: bool) -> list[Figure]:
    """(d) both processes in lockstep on scenarios/default.toml: best of 1 (quick) or 3 runs."""
    runs: list[LockstepRun] = []
    base = "real time (1.0)"
    try:
        with tempfile.TemporaryDirectory() as tmp:
            scenario = (
                ROOT / "scenarios" / "default.toml"
                if quick
                else long_scenario(Path(tmp) / "bench.toml")
            )
            for _ in range(1 if quick else 3):
                runs.append(lockstep_once(scenario, Path(tmp)))
        bad = [r for r in runs if r.fc_exit != 0 or r.sim_exit != 0]
        if bad:
            raise RuntimeError(f"exit codes fc {bad[0].fc_exit}, sim {bad[0].sim_exit}")
    except Exception as exc:
        return [_failed("lockstep_rtf_wall", "lockstep real-time factor (wall)", "x", base, exc),
                _failed("lockstep_rtf_cpu", "lockstep real-time factor (CPU)", "x", base, exc)]
    best_w = max(runs, key=lambda r: r.rtf_wall)
    best_c = max(runs, key=lambda r: r.rtf_cpu)
    runs_json = [asdict(r) for r in runs]
    cycles = best_c.sim_s * CONTROL_RATE_HZ
    met = "met" if best_w.rtf_wall >= RTF_TARGET else "NOT met"
    return [
        Figure("lockstep_rtf_wall", "lockstep real-time factor, sim s / wall s", best_w.rtf_wall,
               "x", base, 1.0, best_w.rtf_wall,
               f"target >= {RTF_TARGET:g}x {met}; best of {len(runs)}: {best_w.sim_s:.1f} sim s "
               f"in {best_w.wall_s:.2f} wall s (worst {min(r.rtf_wall for r in runs):.1f}x)",
               extra={"runs": runs_json}),
        Figure("lockstep_rtf_cpu", "lockstep real-time factor, sim s / CPU s (both)",
               best_c.rtf_cpu, "x", base, 1.0, best_c.rtf_cpu,
               "blocking waits, no spin (the polite default); "
               "CPU per 2 ms cycle: fc "
               f"{1e6 * best_c.cpu_fc_s / cycles:.0f} us + sim "
               f"{1e6 * best_c.cpu_sim_s / cycles:.0f} us",
               extra={"runs": runs_json}),
    ]


# ----------------------------------------------------------------------------- (e) tlog


def bench_tlog(quick: bool) -> Figure:
    """``tools/bench_tlog.py`` in a subprocess: read_tlog msg/s against recv_match msg/s."""
    what, unit, base = "tlog read (read_tlog, all types)", "msg/s", "pymavlink recv_match"
    try:
        # quick (the suite's smoke run): 20,000 messages, one round
        quick_args = ["--quick", "--messages", "20000", "--rounds", "1"]
        out = _run_tool(["tools/bench_tlog.py", *(quick_args if quick else [])], 400)
        pm = re.search(r"^pymavlink recv_match: ([\d,]+) messages.*= ([\d,]+) msg/s", out, re.M)
        rt = re.search(r"^read_tlog: ([\d,]+) messages.*= ([\d,]+) msg/s", out, re.M)
        same = re.search(r"^values identical to pymavlink.*: (\w+)", out, re.M)
        if pm is None or rt is None:
            raise RuntimeError("bench_tlog output not understood")
        rate, rate_pm = _num(rt.group(2)), _num(pm.group(2))
        agree = same is not None and same.group(1) == "yes"
        return Figure("tlog_read", what, rate, unit, base, rate_pm, rate / rate_pm,
                      f"{int(_num(rt.group(1))):,} messages; values identical to pymavlink: "
                      f"{'yes' if agree else 'NO'}", extra={"agree": agree})
    except Exception as exc:
        return _failed("tlog_read", what, unit, base, exc)


# ----------------------------------------------------------------------------- (f) slerp


def _best_time(fn: Callable[[], Any], rounds: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(rounds):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_slerp(quick: bool, pairs: int = SLERP_PAIRS) -> Figure:
    """(f) our batched slerp vs scipy's Slerp on the same random pairs and fractions.

    scipy's Slerp interpolates a keyframe sequence; one call covers all pairs with keyframes
    ``a0, b0, a1, b1, ...`` at times ``0, 1, 2, 3, ...`` evaluated at ``2 i + h_i`` (it also
    builds the unused ``b_i -> a_{i+1}`` segments: that is the cost of the API). Timed: the
    whole job from our quaternion arrays to the result in our convention, both sides. The
    fractions ``h_i`` are those scipy actually sees (``2 i + h_i`` rounded), so both sides solve
    exactly the same problem.
    """
    what, unit, base = f"batched slerp, {pairs:,} pairs", "pairs/s", "scipy Slerp"
    try:
        from scipy.spatial.transform import Rotation, Slerp

        from geometry import quaternion_batch as qb

        rng = np.random.default_rng(1)
        a = rng.normal(size=(pairs, 4))
        b = rng.normal(size=(pairs, 4))
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        # scipy's evaluation time for pair i is 2 i + h_i, which rounds h_i to the resolution of
        # a float near 2 i (up to 2^-31 here); both sides get exactly the h it sees
        t_eval = 2.0 * np.arange(pairs) + rng.uniform(0.0, 1.0, pairs)
        h = t_eval - 2.0 * np.arange(pairs)  # exact (Sterbenz)

        def ours() -> np.ndarray:
            return qb.slerp(a, b, h)

        def scipys() -> np.ndarray:
            keys = np.empty((2 * pairs, 4))
            keys[0::2], keys[1::2] = a, b
            rots = Rotation.from_quat(qb.to_scipy_xyzw(keys))
            sl = Slerp(np.arange(2 * pairs, dtype=float), rots)
            out: np.ndarray = qb.from_scipy_xyzw(sl(t_eval).as_quat())
            return out

        rounds = 1 if quick else 3
        t_ours, q_ours = _best_time(ours, rounds)
        t_scipy, q_scipy = _best_time(scipys, rounds)
        dist = np.minimum(np.abs(q_ours - q_scipy).max(axis=1),
                          np.abs(q_ours + q_scipy).max(axis=1)).max()
        agree = bool(dist <= SLERP_TOL)
        rate, rate_sp = pairs / t_ours, pairs / t_scipy
        return Figure("slerp_batch", what, rate, unit, base, rate_sp, rate / rate_sp,
                      f"max difference as rotations {dist:.1e} "
                      f"({'<=' if agree else 'EXCEEDS'} {SLERP_TOL:g}); "
                      f"{t_ours * 1e3:.0f} ms vs {t_scipy * 1e3:.0f} ms",
                      error="" if agree else f"values differ by {dist:.2e} > {SLERP_TOL:g}",
                      extra={"max_rotation_difference": float(dist), "agree": agree})
    except Exception as exc:
        return _failed("slerp_batch", what, unit, base, exc)


# ----------------------------------------------------------------------------- report

FIGURE_KEYS = ("law_mixer", "physics_single", *(f"batch_{n}" for n in BATCH_SIZES),
               "lockstep_rtf_wall", "lockstep_rtf_cpu", "tlog_read", "slerp_batch")


def _fmt(x: float, unit: str) -> str:
    if not math.isfinite(x):
        return "n/a"
    if unit in ("us", "x"):
        return f"{x:,.2f}" if x < 100 else f"{x:,.0f}"
    return f"{x:,.0f}"


def _fmt_ratio(r: float) -> str:
    if not math.isfinite(r):
        return "n/a"
    return f"{r:.4f}" if r < 0.01 else f"{r:.3f}" if r < 1 else f"{r:,.1f}x"


def table(figs: list[Figure], info: dict[str, str], command: str, elapsed: float) -> str:
    lines = [
        f"Command: `{command}` ({elapsed:.0f} s)",
        "",
        "Machine: " + ", ".join(f"{k} {v}" for k, v in info.items()),
        "",
        "| figure | value | baseline (same run) | baseline value | ratio | notes |",
        "| --- | ---: | --- | ---: | ---: | --- |",
    ]
    for f in figs:
        note = f.note if not f.error else f"ERROR {f.error}"
        lines.append(f"| {f.what} | {_fmt(f.value, f.unit)} {f.unit} | {f.baseline} | "
                     f"{_fmt(f.baseline_value, f.unit)} | {_fmt_ratio(f.ratio)} | {note} |")
    return "\n".join(lines)


def run_suite(quick: bool, only: set[str] | None = None,
              progress: Callable[[str], None] | None = None) -> list[Figure]:
    parts: list[tuple[str, Callable[[], list[Figure]]]] = [
        ("law", lambda: [bench_law(quick)]),
        ("physics", lambda: bench_physics(quick)),
        ("lockstep", lambda: bench_lockstep(quick)),
        ("tlog", lambda: [bench_tlog(quick)]),
        ("slerp", lambda: [bench_slerp(quick, SLERP_QUICK_PAIRS if quick else SLERP_PAIRS)]),
    ]
    figs: list[Figure] = []
    for name, fn in parts:
        if only and name not in only:
            continue
        t0 = time.perf_counter()
        figs += fn()
        if progress is not None:
            progress(f"bench: {name} done in {time.perf_counter() - t0:.1f} s")
    return figs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--quick", action="store_true", help="CI smoke run: short timings")
    ap.add_argument("--json", action="store_true", help="print JSON on stdout (table to stderr)")
    ap.add_argument("--only", action="append", choices=["law", "physics", "lockstep", "tlog",
                                                          "slerp"],
                    help="run only this part (repeatable)")
    args = ap.parse_args(argv)
    command = "python tools/bench.py" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    info = machine_info()
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    figs = run_suite(args.quick, set(args.only) if args.only else None, progress)
    elapsed = time.perf_counter() - t0
    text = table(figs, info, command, elapsed)
    if args.json:
        print(text, file=sys.stderr)
        doc = {"command": command, "quick": args.quick, "elapsed_s": elapsed, "machine": info,
               "figures": {f.key: asdict(f) for f in figs}}
        print(json.dumps(doc, indent=2, allow_nan=True))
    else:
        print(text)
    return 0 if all(not f.error for f in figs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
