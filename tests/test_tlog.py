"""protocol.tlog: the writer, and the columnar reader checked field by field against pymavlink.

Logs are generated with pymavlink's own codec (tools/make_test_tlog.py: the project's message
mix with MAVLink 1 and signed packets and zero-truncated payloads). Corruption tests build the
expected result from the list of records the file was made of: every record whose bytes were not
touched must come back byte-identical, in order.
"""

from __future__ import annotations

import datetime as dt
import importlib.util
import math
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from protocol.tlog import (
    TlogError,
    TlogWriter,
    iter_tlog_packets,
    new_log_path,
    read_tlog,
    x25_crc,
)

ROOT = Path(__file__).resolve().parents[1]
_TS = struct.Struct(">Q")


def _load_generator() -> Any:
    spec = importlib.util.spec_from_file_location(
        "make_test_tlog", ROOT / "tools" / "make_test_tlog.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


gen = _load_generator()


def _records(n: int, seed: int = 0, **kw: Any) -> list[tuple[int, bytes]]:
    return list(gen.generate_records(n, seed=seed, **kw))


def _file_bytes(records: list[tuple[int, bytes]]) -> bytes:
    return b"".join(_TS.pack(t) + p for t, p in records)


def _pymavlink_messages(path: Path) -> list[Any]:
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while True:
        msg = conn.recv_match()
        if msg is None:
            break
        if msg.get_type() != "BAD_DATA":
            out.append(msg)
    conn.close()
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b) and type(a) is type(b)


def _assert_identical_to_pymavlink(path: Path) -> int:
    data = read_tlog(path)
    msgs = _pymavlink_messages(path)
    assert data.stats.records_ok == len(msgs)
    seen: dict[str, int] = {}
    for msg in msgs:
        kind = msg.get_type()
        i = seen.get(kind, 0)
        seen[kind] = i + 1
        arrays = data[kind]
        assert arrays.timestamp_us[i] * 1e-6 == pytest.approx(msg._timestamp, abs=1e-7)
        assert int(arrays.sysid[i]) == msg.get_srcSystem()
        assert int(arrays.compid[i]) == msg.get_srcComponent()
        assert int(arrays.seq[i]) == msg.get_seq()
        assert bool(arrays.signed[i]) == bool(msg.get_header().incompat_flags & 1)
        for name in msg.get_fieldnames():
            mine = arrays.fields[name][i]
            mine_v = mine.tolist() if isinstance(mine, np.ndarray) else mine.item()
            theirs = getattr(msg, name)
            if isinstance(theirs, list):
                assert isinstance(mine_v, list) and len(mine_v) == len(theirs), (kind, name)
                assert all(_same(x, y) for x, y in zip(mine_v, theirs, strict=True)), (kind, name)
            else:
                assert _same(mine_v, theirs), (kind, name, i, mine_v, theirs)
    assert seen == {k: len(v) for k, v in data.messages.items()}
    return len(msgs)


# --------------------------------------------------------------------------------------------
# Exactness against pymavlink
# --------------------------------------------------------------------------------------------


def test_every_field_identical_to_pymavlink(tmp_path: Path) -> None:
    records = _records(20_000, seed=3, mavlink1_fraction=0.05, signed_fraction=0.05)
    path = tmp_path / "mix.tlog"
    path.write_bytes(_file_bytes(records))
    n = _assert_identical_to_pymavlink(path)
    assert n == len(records)
    stats = read_tlog(path).stats
    assert stats.clean and stats.bad_bytes_skipped == 0 and stats.crc_failures == 0
    assert stats.mavlink1_records == sum(p[0] == 0xFE for _, p in records) > 0
    assert stats.signed_records == sum(p[0] == 0xFD and p[2] & 1 for _, p in records) > 0
    # The log really exercises MAVLink 2 truncation (payloads shorter than the full length).
    truncated = sum(
        p[0] == 0xFD and p[1] < mavlink.mavlink_map[p[7] | p[8] << 8].unpacker.size
        for _, p in records
    )
    assert truncated > 1000


def test_types_shapes_and_strings(tmp_path: Path) -> None:
    records = _records(12_000, seed=5)
    path = tmp_path / "shapes.tlog"
    path.write_bytes(_file_bytes(records))
    data = read_tlog(path)
    att = data["ATTITUDE_QUATERNION"]
    assert att["q1"].dtype == np.float32 and att["repr_offset_q"].shape == (len(att), 4)
    assert data["ATTITUDE_TARGET"]["q"].shape == (len(data["ATTITUDE_TARGET"]), 4)
    hil = data["HIL_ACTUATOR_CONTROLS"]
    assert hil["controls"].shape == (len(hil), 16) and hil["time_usec"].dtype == np.uint64
    assert data["ACTUATOR_CONTROL_TARGET"]["controls"].shape[1] == 8
    assert data["SERVO_OUTPUT_RAW"]["servo1_raw"].dtype == np.uint16
    params = data["PARAM_VALUE"]["param_id"]
    assert "SIXTEEN_CHARS_ID" in set(params.tolist())  # 16 chars, no NUL on the wire
    assert all(t.startswith("step ") for t in data["STATUSTEXT"]["text"].tolist())
    ts = att.timestamp_us
    assert ts.dtype == np.int64 and np.all(np.diff(ts) > 0)
    # record_index interleaves the types back into file order.
    order = np.concatenate([m.record_index for m in data.messages.values()])
    assert np.array_equal(np.sort(order), np.arange(len(records)))
    with pytest.raises(KeyError, match="no GPS_RAW_INT"):
        data["GPS_RAW_INT"]


def test_crc_matches_pymavlink_x25() -> None:
    rng = np.random.default_rng(1)
    for length in (0, 1, 2, 7, 40, 255):
        data = rng.integers(0, 256, length, dtype=np.uint8).tobytes()
        assert x25_crc(data) == mavlink.x25crc(data).crc
        ref = mavlink.x25crc(data)
        ref.accumulate(bytes([77]))
        assert x25_crc(data, 77) == ref.crc


def test_message_types_filter_and_progress(tmp_path: Path) -> None:
    path = tmp_path / "f.tlog"
    path.write_bytes(_file_bytes(_records(5_000, seed=2)))
    calls: list[tuple[int, int]] = []
    data = read_tlog(
        path, {"ATTITUDE_TARGET", "HEARTBEAT"}, progress=lambda d, t: calls.append((d, t))
    )
    assert set(data.messages) == {"ATTITUDE_TARGET", "HEARTBEAT"}
    assert "ATTITUDE_QUATERNION" in data.available_types
    assert sum(data.stats.records_by_type.values()) == data.stats.records_ok == 5_000
    size = path.stat().st_size
    assert calls and calls[-1] == (size, size)
    assert all(b[0] >= a[0] for a, b in zip(calls, calls[1:], strict=False))
    assert read_tlog(path, "HEARTBEAT").messages.keys() == {"HEARTBEAT"}
    with pytest.raises(ValueError, match="NOT_A_MESSAGE"):
        read_tlog(path, ["NOT_A_MESSAGE"])


# --------------------------------------------------------------------------------------------
# Corruption: every untouched record survives, the damage is counted
# --------------------------------------------------------------------------------------------


def _assert_packets(path: Path, expected: list[tuple[int, bytes]]) -> None:
    got = list(iter_tlog_packets(path))
    assert len(got) == len(expected)
    assert got == expected


def test_bit_flips_inserted_garbage_truncated_records(tmp_path: Path) -> None:
    records = _records(6_000, seed=7)
    rng = np.random.default_rng(11)
    out = bytearray(rng.integers(0, 256, 23, dtype=np.uint8).tobytes())  # foreign bytes first
    expected: list[tuple[int, bytes]] = []
    bad = 23
    flips = garbage = cuts = 0
    for i, (t, pkt) in enumerate(records):
        rec = bytearray(_TS.pack(t) + pkt)
        if i % 211 == 5:  # flip one bit in the CRC-covered part (after the magic)
            covered = len(pkt) - (13 if pkt[0] == 0xFD and pkt[2] & 1 else 0)
            k = 9 + int(rng.integers(0, covered - 1))
            rec[k] ^= 1 << int(rng.integers(0, 8))
            flips += 1
            bad += len(rec)
        elif i % 307 == 9:  # record cut short: the next one follows right away
            rec = rec[: 8 + int(rng.integers(1, len(pkt)))]
            cuts += 1
            bad += len(rec)
        else:
            expected.append((t, pkt))
        out += rec
        if i % 401 == 13:  # garbage between records, with magic bytes in it
            junk = bytearray(rng.integers(0, 256, 61, dtype=np.uint8).tobytes())
            junk[5] = 0xFD
            junk[30] = 0xFE
            out += junk
            garbage += 1
            bad += len(junk)
    path = tmp_path / "corrupt.tlog"
    path.write_bytes(bytes(out))
    _assert_packets(path, expected)
    stats = read_tlog(path).stats
    assert stats.records_ok == len(expected)
    assert stats.bad_bytes_skipped == bad
    assert stats.truncated_tail_bytes == 0
    # Every flipped record fails its CRC (a cut record may too, when its header survives).
    assert flips <= stats.crc_failures <= flips + cuts
    assert stats.bad_regions >= flips + garbage


def test_truncated_tail_and_damaged_stamp(tmp_path: Path) -> None:
    records = _records(3_000, seed=9)
    body = bytearray(_file_bytes(records))
    # The stamp of record 100 jumps by years: not plausible, skipped without a CRC failure.
    off = sum(8 + len(p) for _, p in records[:100])
    body[off + 1] ^= 0x40
    cut = len(records[-1][1]) // 2
    path = tmp_path / "tail.tlog"
    path.write_bytes(bytes(body[:-cut]))
    expected = records[:100] + records[101:-1]
    _assert_packets(path, expected)
    stats = read_tlog(path).stats
    assert stats.truncated_tail_bytes == 8 + len(records[-1][1]) - cut
    assert stats.bad_bytes_skipped == 8 + len(records[100][1])
    assert stats.crc_failures == 0 and not stats.clean


def test_random_bit_flips_never_lose_untouched_records(tmp_path: Path) -> None:
    records = _records(4_000, seed=13)
    body = bytearray(_file_bytes(records))
    starts = np.cumsum([0] + [8 + len(p) for _, p in records])
    rng = np.random.default_rng(17)
    hit = rng.choice(len(body), 60, replace=False)
    for k in hit:
        body[int(k)] ^= 1 << int(rng.integers(0, 8))
    touched = set((np.searchsorted(starts, hit, side="right") - 1).tolist())
    path = tmp_path / "flips.tlog"
    path.write_bytes(bytes(body))
    got = list(iter_tlog_packets(path))
    untouched = [r for i, r in enumerate(records) if i not in touched]
    got_set = set(got)
    assert all(r in got_set for r in untouched)
    assert len(got) <= len(records)
    # Nothing is invented: whatever is not an original record came from a touched one.
    assert len(set(got) - set(records)) <= len(touched)


def test_packet_inside_a_payload_is_not_a_record(tmp_path: Path) -> None:
    """A whole valid [stamp][packet] hidden in ENCAPSULATED_DATA must not be split out."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    t0 = 1_765_000_000_000_000
    inner = _TS.pack(t0 + 5) + mav.heartbeat_encode(2, 0, 0, 0, 4).pack(mav)
    data = list(inner) + [7] * (253 - len(inner))
    outer = mav.encapsulated_data_encode(1, data).pack(mav)
    records = _records(50, seed=1, t0_us=t0)
    records = records[:20] + [(t0 + 6, outer)] + records[20:]
    path = tmp_path / "nested.tlog"
    path.write_bytes(_file_bytes(records))
    _assert_packets(path, records)
    assert _assert_identical_to_pymavlink(path) == len(records)


def test_unknown_message_id_is_counted_and_skipped(tmp_path: Path) -> None:
    # A MAVLink 2 packet of an ID the common dialect does not define (built by hand).
    payload = bytes(range(10))
    header = bytes([0xFD, len(payload), 0, 0, 0, 1, 1]) + (60000).to_bytes(3, "little")
    crc = x25_crc(header[1:] + payload, 42)
    foreign = header + payload + crc.to_bytes(2, "little")
    records = _records(200, seed=4)
    mixed = records[:50] + [(records[49][0] + 1, foreign)] + records[50:]
    path = tmp_path / "unknown.tlog"
    path.write_bytes(_file_bytes(mixed))
    _assert_packets(path, records)
    assert list(iter_tlog_packets(path, include_unknown=True)) == mixed
    stats = read_tlog(path).stats
    assert stats.unknown_message_ids == 1 and stats.unknown_ids == {60000: 1}
    assert stats.bad_bytes_skipped == 0 and stats.records_ok == len(records)


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


def test_missing_empty_and_garbage_files(tmp_path: Path) -> None:
    with pytest.raises(TlogError, match="no such file"):
        read_tlog(tmp_path / "nope.tlog")
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(TlogError, match="empty"):
        read_tlog(empty)
    with pytest.raises(TlogError, match="empty"):
        list(iter_tlog_packets(empty))
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(TlogError, match="no valid MAVLink packet"):
        read_tlog(junk)
    with pytest.raises(TlogError, match="not a regular file"):
        read_tlog(tmp_path)


def test_single_record_file(tmp_path: Path) -> None:
    records = _records(1, seed=0)
    path = tmp_path / "one.tlog"
    path.write_bytes(_file_bytes(records))
    _assert_packets(path, records)
    assert read_tlog(path).stats.clean


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


def test_writer_round_trip_byte_identical(tmp_path: Path) -> None:
    packets = [p for _, p in _records(3_000, seed=21)]
    path = tmp_path / "logs" / "w.tlog"
    writer = TlogWriter(path, flush_records=100)
    assert not path.parent.exists()  # no I/O in __init__
    with writer:
        for p in packets[:1000]:
            writer.write(p)  # wall clock stamps
        for i, p in enumerate(packets[1000:]):
            writer.write(p, t_us=1_765_000_000_000_000 + i)
    assert writer.records_written == len(packets) and not writer.is_open
    assert writer.bytes_written == path.stat().st_size
    got = list(iter_tlog_packets(path))
    assert [p for _, p in got] == packets
    stamps = np.array([t for t, _ in got[:1000]])
    assert np.all(np.diff(stamps) >= 0)
    assert [t for t, _ in got[1000:]] == [1_765_000_000_000_000 + i for i in range(2000)]
    _assert_identical_to_pymavlink(path)


def test_writer_flushes_periodically_and_on_request(tmp_path: Path) -> None:
    pkt = _records(1)[0][1]
    path = tmp_path / "f.tlog"
    w = TlogWriter(path, flush_records=10, flush_bytes=1 << 20, flush_interval_s=3600)
    w.open()
    t = 1_765_000_000_000_000
    for i in range(9):
        w.write(pkt, t + i)
    assert path.stat().st_size == 0  # still buffered
    w.write(pkt, t + 9)
    assert path.stat().st_size == 10 * (8 + len(pkt))
    w.write(pkt, t + 10)
    w.flush()
    assert path.stat().st_size == 11 * (8 + len(pkt))
    # A stamp past the interval flushes at once.
    w2 = TlogWriter(tmp_path / "g.tlog", flush_records=1000, flush_interval_s=0.5).open()
    w2.write(pkt, t)
    w2.write(pkt, t + 600_000)
    assert (tmp_path / "g.tlog").stat().st_size == 2 * (8 + len(pkt))
    w2.close()
    w.close()
    w.close()  # harmless
    with pytest.raises(ValueError, match="closed"):
        w.write(pkt)
    appended = TlogWriter(path, append=True).open()
    appended.write(pkt, t + 11)
    appended.close()
    assert len(list(iter_tlog_packets(path))) == 12


def test_new_log_path_unique_and_timestamped(tmp_path: Path) -> None:
    now = dt.datetime(2026, 12, 13, 22, 40, 1)
    a = new_log_path(tmp_path / "logs", "fc", now=now)
    b = new_log_path(tmp_path / "logs", "fc", now=now)
    c = new_log_path(tmp_path / "logs", "sitl", now=now)
    assert a.name == "2026-12-13_22-40-01_fc.tlog"
    assert len({a, b, c}) == 3 and all(p.exists() for p in (a, b, c))
    assert re.fullmatch(r"2026-12-13_22-40-01_fc_\d+\.tlog", b.name)
    with pytest.raises(ValueError):
        new_log_path(tmp_path, "a/b")


def test_sim_clock_stamps_the_run_start_plus_the_simulated_time(tmp_path: Path) -> None:
    """Lockstep: each record is stamped base + t_sim (us), whatever the wall clock does."""
    from pymavlink.dialects.v20 import common as mavlink

    from protocol.tlog import SimClock, TlogWriter, read_tlog

    t_sim = [0.0]
    clock = SimClock(lambda: t_sim[0], base_us=1_700_000_000_000_000)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    path = tmp_path / "sim.tlog"
    with TlogWriter(path, clock_us=clock) as w:
        for k in range(50):
            t_sim[0] = 0.25 * k
            msg = mavlink.MAVLink_attitude_quaternion_message(
                int(250 * k), 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4)
            w.write(msg.pack(mav))
    aq = read_tlog(path, ["ATTITUDE_QUATERNION"]).get("ATTITUDE_QUATERNION")
    assert aq is not None and len(aq) == 50
    assert list(aq.timestamp_us - 1_700_000_000_000_000) == [
        int(t) * 1000 for t in aq["time_boot_ms"]]
