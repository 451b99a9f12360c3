"""Benchmark: protocol.tlog.read_tlog against pymavlink's recv_match() loop on one tlog.

    .venv/bin/python tools/bench_tlog.py            # 1,000,000 messages, pymavlink on 200,000
    .venv/bin/python tools/bench_tlog.py --quick    # 100,000 messages, pymavlink on all

Generates a synthetic tlog (tools/make_test_tlog.py: the project's lockstep message mix, 3%
MAVLink 1, 3% signed) in a temporary directory. pymavlink reads the first ``--pymavlink-messages``
records (a prefix of the same log, written as its own file) with
``mavutil.mavlink_connection(path, dialect="common")`` and ``recv_match()`` until None; its rate
is scaled to the full log. read_tlog reads the full log. Both run in this one process, taking
turns for ``--rounds`` rounds (each round: pymavlink once, read_tlog ``--repeat`` times), so they
see the same machine load; the best time of each counts. Also checks that both readers agree on
every field of the first 200 messages of each type, and that read_tlog finds every record.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol.tlog import read_tlog  # noqa: E402


def _load_generator() -> Any:
    where = ROOT / "tools" / "make_test_tlog.py"
    spec = importlib.util.spec_from_file_location("make_test_tlog", where)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pymavlink_read(path: Path) -> tuple[int, float, dict[str, list[Any]]]:
    from pymavlink import mavutil

    t0 = time.perf_counter()
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    count = 0
    first: dict[str, list[Any]] = {}
    while True:
        msg = conn.recv_match()
        if msg is None:
            break
        count += 1
        kind = msg.get_type()
        if kind not in first:
            first[kind] = []
        if len(first[kind]) < 200:
            first[kind].append(msg)
    elapsed = time.perf_counter() - t0
    conn.close()
    return count, elapsed, first


def _agree(path: Path, first: dict[str, list[Any]]) -> bool:
    data = read_tlog(path)
    for kind, msgs in first.items():
        arrays = data[kind]
        for i, msg in enumerate(msgs):
            if abs(arrays.timestamp_us[i] * 1e-6 - msg._timestamp) > 1e-6:
                return False
            for name in msg.get_fieldnames():
                mine = arrays.fields[name][i]
                theirs = getattr(msg, name)
                mine_v = mine.tolist() if isinstance(mine, np.ndarray) else mine.item()
                if mine_v != theirs and not (mine_v != mine_v and theirs != theirs):
                    return False
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="100,000 messages (pymavlink on all)")
    parser.add_argument("--messages", type=int, default=None, help="messages in the log")
    parser.add_argument(
        "--pymavlink-messages", type=int, default=None, help="prefix pymavlink reads"
    )
    parser.add_argument("--repeat", type=int, default=3, help="read_tlog runs per round")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of both readers")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    n = args.messages or (100_000 if args.quick else 1_000_000)
    n_pm = min(n, args.pymavlink_messages or (n if args.quick else 200_000))

    gen = _load_generator()
    with tempfile.TemporaryDirectory() as tmp:
        full = Path(tmp) / "bench.tlog"
        prefix = Path(tmp) / "prefix.tlog"
        t0 = time.perf_counter()
        records = list(gen.generate_records(n, seed=args.seed))
        gen.write_tlog(full, iter(records))
        gen.write_tlog(prefix, iter(records[:n_pm]))
        del records
        size = full.stat().st_size
        print(f"generated {n:,} messages ({size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s")

        t_pm = best = float("inf")
        data = None
        first: dict[str, list[Any]] = {}
        count_pm = 0
        for _ in range(args.rounds):
            count_pm, t, first = _pymavlink_read(prefix)
            t_pm = min(t_pm, t)
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                data = read_tlog(full)
                best = min(best, time.perf_counter() - t0)
        assert data is not None
        rate_pm = count_pm / t_pm
        print(
            f"pymavlink recv_match: {count_pm:,} messages in {t_pm:.2f} s = {rate_pm:,.0f} msg/s"
            f" (best of {args.rounds}; full log scaled: {n / rate_pm:.1f} s)"
        )
        rate = data.stats.records_ok / best
        print(
            f"read_tlog: {data.stats.records_ok:,} messages in {best:.3f} s = {rate:,.0f} msg/s"
            f" (best of {args.rounds * args.repeat}; {size / best / 1e6:.0f} MB/s)"
        )
        print(f"speed-up: {rate / rate_pm:.1f}x")
        ok = data.stats.records_ok == n and data.stats.clean and _agree(prefix, first)
        print(f"values identical to pymavlink on the checked records: {'yes' if ok else 'NO'}")
        return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
