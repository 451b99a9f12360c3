#!/usr/bin/env python3
"""The compute of one lockstep control period on the truth path and on the estimator path,
in one process and in CPU time (no sockets, no scheduling): what each side computes per period.

    .venv/bin/python tools/bench_sensor_compute.py [--periods 3000] [--rounds 5]

Simulator side: the period's physics (on the stand) and, on the estimator path, the IMU samples
(sitl/sensors.py) and the bundle (HIL_SENSOR per sample, HIL_STATE_QUATERNION every period,
SYSTEM_TIME), on the truth path ATTITUDE_QUATERNION. The estimator path packs its ground truth
after the period's datagram is sent (SensorEncoder.after_send, while the flight controller
works): that part is counted in the simulator's CPU and reported apart, as it is off the
lockstep's critical path when the two processes have a core each. Flight-controller side:
decoding that (fc/estimation/fc_link.py SensorPath with the estimator and the control filters,
or the ATTITUDE_QUATERNION fast path) and the control step (FlightCore.on_attitude: the SLERP
law and the mixer), armed, holding level. The real lockstep speed also pays the system calls
and the wake-ups of two processes (tools/bench_sensor_path.py); on a loaded machine those
dominate and vary by a factor of four from run to run, which this benchmark leaves out. Paired
rounds (both paths back to back); the ratio is the median of the rounds' ratios.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fc.core import FlightCore  # noqa: E402
from fc.estimation.fc_link import SensorPath  # noqa: E402
from fc.params.table import default_params  # noqa: E402
from geometry import quaternion as qm  # noqa: E402
from protocol.mavlink import FastUnpacker, MavCodec, mavlink  # noqa: E402
from sitl.process import SimConfig, SimulatorCore, TelemetryEncoder  # noqa: E402
from sitl.sensors import SensorEncoder, sensor_model_for  # noqa: E402
from sitl.vehicle import default_vehicle  # noqa: E402


def _no_log(packet: bytes) -> None:
    """The tlog's place (no log here)."""


def _one(estimator: bool, periods: int) -> tuple[float, float, float]:
    """(simulator us, flight controller us, simulator us after the send) of CPU per period;
    the first includes the third."""
    veh = default_vehicle()
    core = SimulatorCore(veh, SimConfig(lockstep=True, stand=True,
                                        truth_divider=1 if estimator else 10))
    codec = MavCodec(1, 51)
    enc = TelemetryEncoder(codec)
    senc = SensorEncoder(codec)
    if estimator:
        core.attach_sensors(sensor_model_for(None, veh, core.config.physics_rate_hz, 1))
    fcore = FlightCore(default_params())
    fcodec = MavCodec(1, 1)
    path = SensorPath(fcodec, fcore) if estimator else None
    aq = FastUnpacker(fcodec, mavlink.MAVLink_attitude_quaternion_message)
    fcore.set_target(qm.IDENTITY, 0.52, t_sim=0.0, t_wall=0.0)
    fcore.arm(0.0, force=True)
    tt = time.thread_time
    t_sim = t_fc = t_after = 0.0
    motors = (0.5, 0.5, 0.5, 0.5)
    for k in range(periods):
        t0 = tt()
        core.on_actuator(core.time_us, motors, 128)
        core.advance_period()
        if estimator:
            bundle, _ = senc.encode(core, enc, heartbeat=False)
            data = b"".join(bundle)
        else:
            data = enc.attitude(core.telemetry())
        t1 = tt()
        t = k * 0.002
        if path is not None:
            path.on_datagram(data, _no_log)
            _, q, w = path.answer
        else:
            got = aq.unpack(data)
            assert got is not None
            f = got[2]
            q, w = (f[1], f[2], f[3], f[4]), (f[5], f[6], f[7])
        motors = fcore.on_attitude(t, q, w, t).motors
        t2 = tt()
        if estimator:  # the simulator's work after the send (its truth, for the next bundle)
            senc.after_send(core, enc)
            t_after += tt() - t2
        t_sim += t1 - t0
        t_fc += t2 - t1
    return (t_sim + t_after) / periods * 1e6, t_fc / periods * 1e6, t_after / periods * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--periods", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    rows = []
    for _ in range(args.rounds):
        ts, tf, _ = _one(False, args.periods)
        es, ef, ea = _one(True, args.periods)
        rows.append((ts, tf, es, ef, (es + ef) / (ts + tf), ea, (es - ea + ef) / (ts + tf)))
    med = [statistics.median(r[i] for r in rows) for i in range(7)]
    print(f"compute per period (CPU, median of {args.rounds}): truth path sim {med[0]:.0f} us + "
          f"fc {med[1]:.0f} us; estimator path sim {med[2]:.0f} us (of which {med[5]:.0f} us "
          f"after the send) + fc {med[3]:.0f} us; estimator / truth {med[4]:.2f}x in all, "
          f"{med[6]:.2f}x on the critical path; load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
