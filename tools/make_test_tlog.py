"""Generate a synthetic .tlog with pymavlink's own codec (for tests and benchmarks).

The mix imitates a lockstep run of this project: ATTITUDE_QUATERNION and HIL_ACTUATOR_CONTROLS
at the loop rate, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET and SERVO_OUTPUT_RAW at a fifth of
it, HEARTBEAT now and then, a few STATUSTEXT and PARAM_VALUE. A fraction of the packets is
MAVLink 1 and a fraction is signed MAVLink 2; many payloads end in zeros, so MAVLink 2 truncates
them. Values are drawn from an explicit ``numpy.random.Generator`` (reproducible by seed).

    python tools/make_test_tlog.py OUT.tlog --messages 100000 --seed 1
"""

from __future__ import annotations

import argparse
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

_TS = struct.Struct(">Q")
SIGNING_KEY = bytes(range(32))
"""The key the generator signs with (tests may check signatures with it)."""


def generate_records(
    n_messages: int,
    *,
    seed: int = 0,
    t0_us: int = 1_765_000_000_000_000,
    mavlink1_fraction: float = 0.03,
    signed_fraction: float = 0.03,
) -> Iterator[tuple[int, bytes]]:
    """Yield ``n_messages`` (timestamp in us since the Unix epoch, packet bytes) pairs.

    Timestamps increase by a few hundred microseconds per record (wall clock of a fast run).
    """
    rng = np.random.default_rng(seed)
    plain = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key = SIGNING_KEY
    signer.signing.sign_outgoing = True
    signer.signing.link_id = 3
    signer.signing.timestamp = 1000

    t_us = t0_us
    seq = 0
    # Draw random numbers in batches: one call per message would dominate the run time.
    batch = 4096
    u = rng.random((batch, 24))
    k = 0
    for i in range(n_messages):
        if k == batch:
            u = rng.random((batch, 24))
            k = 0
        r = u[k]
        k += 1
        t_us += 150 + int(r[0] * 200)
        t_boot_ms = (t_us - t0_us) // 1000
        slot = i % 10
        msg: mavlink.MAVLink_message
        if i % 997 == 0:
            msg = plain.heartbeat_encode(2, 0, 129, (6 << 16), 4)
        elif i % 4999 == 7:
            text = f"step {i} at {t_boot_ms / 1000:.3f} s"
            msg = plain.statustext_encode(6, text.encode("ascii"), 0, 0)
        elif i % 3001 == 11:
            name = f"ATT_P_{i % 97}".encode("ascii")
            if i % 2:
                name = b"SIXTEEN_CHARS_ID"  # exactly 16: no NUL on the wire
            msg = plain.param_value_encode(name, float(r[1] * 10), 9, 120, i % 120)
        elif slot in (0, 2, 4, 6, 8):
            w, x, y, z = r[1] - 0.5, r[2] - 0.5, r[3] - 0.5, r[4] - 0.5
            norm = float(np.sqrt(w * w + x * x + y * y + z * z)) or 1.0
            yawspeed = 0.0 if r[5] < 0.3 else float(r[6] - 0.5)
            msg = plain.attitude_quaternion_encode(
                t_boot_ms,
                w / norm,
                x / norm,
                y / norm,
                z / norm,
                float(r[7] - 0.5),
                float(r[8] - 0.5),
                yawspeed,
            )
        elif slot in (1, 3, 5, 7):
            controls = [float(v) for v in r[9:13]] + [0.0] * 12
            flags = 0 if r[13] < 0.5 else 1
            msg = plain.hil_actuator_controls_encode(t_us - t0_us, controls, 8, flags)
        else:
            kind = int(r[14] * 3)
            if kind == 0:
                msg = plain.attitude_target_encode(
                    t_boot_ms,
                    7,
                    [1.0, float(r[15] - 0.5), 0.0, float(r[16] - 0.5)],
                    0.0,
                    0.0,
                    0.0,
                    float(r[17]),
                )
            elif kind == 1:
                controls8 = [float(v) for v in r[15:19]] + [0.0] * 4
                msg = plain.actuator_control_target_encode(t_us - t0_us, 0, controls8)
            else:
                pwm = [1000 + int(v * 1000) for v in r[15:19]]
                msg = plain.servo_output_raw_encode(
                    (t_us - t0_us) & 0xFFFFFFFF,
                    0,
                    *pwm,
                    0,
                    0,
                    0,
                    0,
                )
        draw = r[20]
        mav = plain
        force_v1 = False
        if draw < mavlink1_fraction:
            force_v1 = True
        elif draw < mavlink1_fraction + signed_fraction:
            mav = signer
        mav.seq = seq
        seq = (seq + 1) & 0xFF
        yield t_us, msg.pack(mav, force_mavlink1=force_v1)


def write_tlog(path: str | Path, records: Iterator[tuple[int, bytes]]) -> int:
    """Write (t_us, packet) records as a .tlog; return how many were written."""
    n = 0
    out = bytearray()
    with open(path, "wb") as f:
        for t_us, packet in records:
            out += _TS.pack(t_us)
            out += packet
            n += 1
            if len(out) > 1 << 20:
                f.write(out)
                out.clear()
        f.write(out)
    return n


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="output .tlog path")
    parser.add_argument("--messages", type=int, default=100_000, help="number of messages")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    args = parser.parse_args(argv)
    n = write_tlog(args.out, generate_records(args.messages, seed=args.seed))
    print(f"wrote {n} messages to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
