#!/usr/bin/env python3
"""A/B of the estimator path's compute per lockstep period: another revision's sensor model and
encoder (sitl/sensors.py) and flight-controller sensor link (fc/estimation/fc_link.py) against
this checkout's, one period of each in turn, with the truth path beside them.

    .venv/bin/python tools/bench_sensor_ab.py [--base main] [--periods 3000] [--rounds 5]

Three rigs run in one process, each as tools/bench_sensor_compute.py runs its paths (the
simulator's period on the stand, its datagram, the flight controller's decoding and control
step, armed, holding level): the truth path, the estimator path with ``--base``'s two modules
(read with ``git show``), and the estimator path with this checkout's. They take turns period
by period, so that the machine's load (six engineers share two cores here) hits all three
alike; the figures are CPU time (``time.thread_time``), medians over the rounds. Reported per
period: the simulator's part before its datagram goes out plus the flight controller's (the
lockstep's critical path: each waits for the other) and, apart, the simulator's part after the
send (``SensorEncoder.after_send``, where this checkout has one), which runs while the flight
controller works when the two processes have a core each. The rest of the tree (physics, the
law, the codec) is this checkout's for all three. The real processes' wall clock is
tools/bench_sensor_path.py.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import fc.estimation.fc_link as this_link  # noqa: E402
import sitl.sensors as this_sensors  # noqa: E402
from fc.core import FlightCore  # noqa: E402
from fc.params.table import default_params  # noqa: E402
from geometry import quaternion as qm  # noqa: E402
from protocol.mavlink import FastUnpacker, MavCodec, mavlink  # noqa: E402
from sitl.process import SimConfig, SimulatorCore, TelemetryEncoder  # noqa: E402
from sitl.vehicle import default_vehicle  # noqa: E402

MODULES = ("sitl/sensors.py", "fc/estimation/fc_link.py")


def _load(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def base_modules(rev: str, folder: Path) -> tuple[ModuleType, ModuleType]:
    """``rev``'s sitl/sensors.py and fc/estimation/fc_link.py as modules of their own.

    Raises:
        SystemExit: ``rev`` is not a revision of this repository, lacks the files, or they do
            not import beside this checkout.
    """
    out = []
    for i, rel in enumerate(MODULES):
        try:
            text = subprocess.run(["git", "show", f"{rev}:{rel}"], cwd=ROOT, check=True,
                                  capture_output=True, text=True).stdout
        except (OSError, subprocess.CalledProcessError) as exc:
            err = getattr(exc, "stderr", "") or str(exc)
            raise SystemExit(f"bench_sensor_ab: cannot read {rel} at '{rev}': "
                             f"{err.strip()}") from None
        p = folder / f"base_{i}.py"
        p.write_text(text)
        try:
            out.append(_load(f"_bench_base_{i}", p))
        except Exception as exc:  # noqa: BLE001 - any import-time failure, said plainly
            raise SystemExit(f"bench_sensor_ab: {rel} at '{rev}' does not load beside this "
                             f"checkout ({type(exc).__name__}: {exc}); pick a revision "
                             f"closer to it") from None
    return out[0], out[1]


class Rig:
    """One lockstep pair in one process (tools/bench_sensor_compute.py's loop, by period)."""

    def __init__(self, estimator: bool, sensors: Any, link: Any) -> None:
        veh = default_vehicle()
        self.estimator = estimator
        self.core = SimulatorCore(veh, SimConfig(lockstep=True, stand=True,
                                                 truth_divider=1 if estimator else 10))
        codec = MavCodec(1, 51)
        self.enc = TelemetryEncoder(codec)
        self.senc = sensors.SensorEncoder(codec)
        if estimator:
            self.core.attach_sensors(
                sensors.sensor_model_for(None, veh, self.core.config.physics_rate_hz, 1))
        self.fcore = FlightCore(default_params())
        fcodec = MavCodec(1, 1)
        self.path = link.SensorPath(fcodec, self.fcore) if estimator else None
        self.aq = FastUnpacker(fcodec, mavlink.MAVLink_attitude_quaternion_message)
        self.fcore.set_target(qm.IDENTITY, 0.52, t_sim=0.0, t_wall=0.0)
        self.fcore.arm(0.0, force=True)
        self.after = getattr(self.senc, "after_send", None) if estimator else None
        self.motors: tuple[float, ...] = (0.5,) * 4
        self.k = 0
        self.t_sim = self.t_fc = self.t_after = 0.0

    def period(self) -> None:
        tt = time.thread_time
        core = self.core
        t0 = tt()
        core.on_actuator(core.time_us, self.motors, 128)
        core.advance_period()
        if self.estimator:
            bundle, _ = self.senc.encode(core, self.enc, heartbeat=False)
            data = b"".join(bundle)
        else:
            data = self.enc.attitude(core.telemetry())
        t1 = tt()
        t = self.k * 0.002
        if self.path is not None:
            self.path.on_datagram(data, _no_log)
            _, q, w = self.path.answer
        else:
            got = self.aq.unpack(data)
            assert got is not None
            f = got[2]
            q, w = (f[1], f[2], f[3], f[4]), (f[5], f[6], f[7])
        self.motors = self.fcore.on_attitude(t, q, w, t).motors
        t2 = tt()
        self.t_sim += t1 - t0
        self.t_fc += t2 - t1
        if self.after is not None:
            self.after(core, self.enc)
            self.t_after += tt() - t2
        self.k += 1

    def per_period_us(self) -> tuple[float, float, float]:
        n = self.k
        return self.t_sim / n * 1e6, self.t_fc / n * 1e6, self.t_after / n * 1e6


def _no_log(packet: bytes) -> None:
    """The tlog's place (no log here)."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default="main", help="git revision to compare with (main)")
    ap.add_argument("--periods", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    if args.periods < 100 or args.rounds < 1:
        ap.error("--periods must be >= 100 and --rounds >= 1")
    with tempfile.TemporaryDirectory() as tmp:
        base_s, base_l = base_modules(args.base, Path(tmp))
    rows: dict[str, list[tuple[float, float, float]]] = {"truth": [], "base": [], "this": []}
    for _ in range(args.rounds):
        rigs = {"truth": Rig(False, this_sensors, this_link), "base": Rig(True, base_s, base_l),
                "this": Rig(True, this_sensors, this_link)}
        for _k in range(args.periods):
            for rig in rigs.values():
                rig.period()
        for name, rig in rigs.items():
            rows[name].append(rig.per_period_us())
    med = {k: tuple(statistics.median(r[i] for r in v) for i in range(3)) for k, v in rows.items()}
    truth = med["truth"][0] + med["truth"][1]
    for name, label in (("truth", "truth path"), ("base", f"estimator path at {args.base}"),
                        ("this", "estimator path here")):
        s, f, a = med[name]
        after = f" (+ {a:.1f} us after the send)" if name != "truth" and a > 0.0 else ""
        print(f"{label}: sim {s:.1f} + fc {f:.1f} = {s + f:.1f} us per period on the critical "
              f"path{after}; {(s + f) / truth:.2f}x the truth path")
    ratios = [(t[0] + t[1]) / (b[0] + b[1]) for t, b in zip(rows["this"], rows["base"],
                                                          strict=True)]
    print(f"critical path, here / {args.base}, per round: "
          f"{' '.join(f'{r:.3f}' for r in ratios)}; median {statistics.median(ratios):.3f}; "
          f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
