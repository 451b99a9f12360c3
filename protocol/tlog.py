"""MAVLink telemetry logs (.tlog): a cheap writer and a fast, exact columnar reader.

A .tlog is a plain concatenation of records ``[uint64 big-endian microseconds since the Unix
epoch][one MAVLink 1 or MAVLink 2 packet]``, as pymavlink, MAVProxy and QGroundControl write it.
The stamp is the wall clock when the record was written (in lockstep, our flight controller
stamps the wall clock at the start of the run plus the simulated time instead, through
:class:`SimClock`, so standard tools show the flight's own time axis); the message inside
carries its own time.

Writer: :class:`TlogWriter` (buffered, opened in :meth:`TlogWriter.open` or ``with``) and
:func:`new_log_path` (one timestamped file per run).

Reader: :func:`read_tlog` returns per message type columnar numpy arrays (:class:`TlogData`).
It reads the whole file, then works on all records at once with numpy:

1. candidates: every position ``p`` whose byte ``p + 8`` is a MAVLink magic (0xFD, 0xFE), with
   the length implied by the header. A candidate whose timestamp is not within
   :data:`PLAUSIBLE_WINDOW_US` of a nearby "anchor" (a candidate whose successor in the layout
   is also a candidate and whose stamp agrees with the next or previous such one) is dropped.
   Every candidate is judged on its own, so reading resumes right after corrupt, truncated or
   foreign bytes, and nothing valid is lost however the bytes before it were damaged.
2. CRC: CRC-16/MCRF4XX (x25) with the message's CRC_EXTRA, vectorised over all candidates of
   one CRC length (two bytes per step through a 65536-entry table).
3. layout: valid records that overlap an earlier valid record are dropped (a packet-looking
   byte run inside a payload); the bytes not covered by a valid record are counted as skipped.
4. decode: per message type, payloads are zero-padded to full length (MAVLink 2 truncation) and
   viewed through a numpy structured dtype in wire order (fields sorted by size, as in
   pymavlink's generated ``unpacker``), then split into one array per field.

Values are identical to pymavlink's ``recv_match()``: numbers keep their wire dtype, array fields
are 2-D, ``char[]`` fields are ``str`` arrays cut at the first NUL and decoded as ASCII with
replacement, as pymavlink does.
"""

from __future__ import annotations

import datetime as _dt
import os
import re
import struct
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from types import ModuleType
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "PLAUSIBLE_WINDOW_US",
    "MessageArrays",
    "TlogData",
    "TlogError",
    "TlogStats",
    "TlogWriter",
    "iter_tlog_packets",
    "new_log_path",
    "read_tlog",
    "x25_crc",
]

_TS = struct.Struct(">Q")

PLAUSIBLE_WINDOW_US = 3 * 24 * 3600 * 1_000_000
"""A record's stamp must be within this many microseconds of a nearby good record's stamp
(3 days, the rule pymavlink's own tlog reader uses when it resynchronises)."""

_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD
_MAX_RECORD = 8 + 10 + 255 + 2 + 13
_PAD = 1024  # zero bytes after the file data, so fixed-width gathers never run off the end
_READ_CHUNK = 8 << 20


class TlogError(Exception):
    """A .tlog cannot be read: missing, empty, or without a single valid packet."""


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


def new_log_path(
    log_dir: str | os.PathLike[str],
    prefix: str,
    *,
    now: _dt.datetime | None = None,
) -> Path:
    """Create and return a new, empty, uniquely named log file for this run.

    The name is ``YYYY-MM-DD_HH-MM-SS_<prefix>.tlog`` in local time (``now`` overrides the
    clock); if that file exists, ``_2``, ``_3``, ... is appended before the suffix. The file is
    created atomically (``O_EXCL``), so two processes or two calls in the same second never get
    the same path. ``log_dir`` is created if missing.
    """
    if not prefix or "/" in prefix or os.sep in prefix:
        raise ValueError(f"bad log prefix {prefix!r}")
    directory = Path(log_dir)
    directory.mkdir(parents=True, exist_ok=True)
    stamp = (now or _dt.datetime.now()).strftime("%Y-%m-%d_%H-%M-%S")
    n = 1
    while True:
        name = f"{stamp}_{prefix}.tlog" if n == 1 else f"{stamp}_{prefix}_{n}.tlog"
        path = directory / name
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            n += 1
            continue
        os.close(fd)
        return path


class SimClock:
    """Record stamps for a lockstep run: the wall clock when the clock was made (us since the
    Unix epoch) plus the simulated time (s) that ``t_sim()`` returns, so a 23 s flight spans
    23 s in the tlog however fast it ran. Call it for the stamp (us)."""

    __slots__ = ("base_us", "t_sim")

    def __init__(self, t_sim: Callable[[], float], base_us: int | None = None) -> None:
        self.base_us = time.time_ns() // 1000 if base_us is None else int(base_us)
        self.t_sim = t_sim

    def __call__(self) -> int:
        return self.base_us + int(self.t_sim() * 1e6)


class TlogWriter:
    """Buffered .tlog writer: one record per :meth:`write`, cheap enough for every packet.

    Records collect in memory and go to the file when ``flush_records`` records or
    ``flush_bytes`` bytes are pending, when a record's stamp is ``flush_interval_s`` past the
    last flush, on :meth:`flush` and on :meth:`close`. Not thread-safe: one writer per thread
    (or guard it). The file opens in :meth:`open` (or on entering ``with``), never in
    ``__init__``; ``append=True`` appends to an existing log instead of truncating it.
    ``clock_us``: where a record's stamp comes from when :meth:`write` is given none (us since
    the Unix epoch; default the wall clock; a :class:`SimClock` in lockstep).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        append: bool = False,
        flush_records: int = 256,
        flush_bytes: int = 64 * 1024,
        flush_interval_s: float = 1.0,
        clock_us: Callable[[], int] | None = None,
    ) -> None:
        if flush_records < 1 or flush_bytes < 1 or flush_interval_s <= 0:
            raise ValueError("flush_records, flush_bytes and flush_interval_s must be positive")
        self._path = Path(path)
        self._append = append
        self._flush_records = flush_records
        self._flush_bytes = flush_bytes
        self._flush_interval_us = int(flush_interval_s * 1e6)
        self._file: BinaryIO | None = None
        self._buf = bytearray()
        self._pending = 0
        self._last_flush_us = -1
        self._records_written = 0
        self._bytes_written = 0
        self._clock_us = clock_us

    @property
    def path(self) -> Path:
        """Where the log is written."""
        return self._path

    @property
    def records_written(self) -> int:
        """Records accepted by :meth:`write` since construction (flushed or still buffered)."""
        return self._records_written

    @property
    def bytes_written(self) -> int:
        """Bytes (stamps and packets) accepted by :meth:`write` since construction."""
        return self._bytes_written

    @property
    def is_open(self) -> bool:
        return self._file is not None

    def open(self) -> TlogWriter:
        """Open (create, truncate or append to) the file; return ``self``. Raises OSError."""
        if self._file is not None:
            raise RuntimeError(f"{self._path} is already open")
        self._path.parent.mkdir(parents=True, exist_ok=True)
        # Unbuffered: the bytearray is the buffer, so each flush is a single write() call.
        self._file = open(self._path, "ab" if self._append else "wb", buffering=0)
        self._last_flush_us = -1  # the first record's stamp starts the flush interval
        return self

    def write(self, packet: bytes | bytearray | memoryview, t_us: int | None = None) -> None:
        """Append one record: ``t_us`` (us since the Unix epoch; the writer's clock if None)
        and the raw packet bytes exactly as sent or received. Raises ValueError when closed."""
        if self._file is None:
            raise ValueError(f"write to a closed TlogWriter ({self._path})")
        if t_us is None:
            t_us = time.time_ns() // 1000 if self._clock_us is None else self._clock_us()
        buf = self._buf
        buf += _TS.pack(t_us)
        buf += packet
        self._records_written += 1
        self._bytes_written += 8 + len(packet)
        self._pending += 1
        if self._last_flush_us < 0:
            self._last_flush_us = t_us
        if (
            self._pending >= self._flush_records
            or len(buf) >= self._flush_bytes
            or t_us - self._last_flush_us >= self._flush_interval_us
        ):
            self._flush(t_us)

    def flush(self) -> None:
        """Write the buffered records to the file (no fsync)."""
        if self._file is not None:
            self._flush(-1)

    def _flush(self, t_us: int) -> None:
        assert self._file is not None
        if self._buf:
            self._file.write(self._buf)
            self._buf.clear()
        self._pending = 0
        self._last_flush_us = t_us

    def close(self) -> None:
        """Flush and close; closing twice is harmless."""
        if self._file is None:
            return
        try:
            self.flush()
        finally:
            self._file.close()
            self._file = None

    def __enter__(self) -> TlogWriter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Reader: result types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MessageArrays:
    """All records of one message type, in file order, as columns.

    ``fields`` maps each field (pymavlink's ``fieldnames`` order) to an array with one row per
    record: the wire dtype (``float32``, ``uint16``, ...), 2-D for array fields (``q`` (n, 4),
    ``controls`` (n, 16)), ``str`` for ``char[]`` fields. Per record also: ``timestamp_us``
    (int64, the tlog stamp, us since the Unix epoch), ``record_index`` (int64, position among
    all valid records of the file, for merging types in order), ``sysid``, ``compid``, ``seq``
    (uint8, from the header) and ``signed`` (bool, MAVLink 2 signature present; not verified).
    ``msg["name"]`` gives a field or one of the per-record columns.
    """

    name: str
    msgid: int
    timestamp_us: NDArray[np.int64]
    record_index: NDArray[np.int64]
    sysid: NDArray[np.uint8]
    compid: NDArray[np.uint8]
    seq: NDArray[np.uint8]
    signed: NDArray[np.bool_]
    fields: dict[str, NDArray[Any]]

    def __len__(self) -> int:
        return int(self.timestamp_us.shape[0])

    def __getitem__(self, key: str) -> NDArray[Any]:
        if key in self.fields:
            return self.fields[key]
        if key in ("timestamp_us", "record_index", "sysid", "compid", "seq", "signed"):
            value: NDArray[Any] = getattr(self, key)
            return value
        raise KeyError(f"{self.name} has no field {key!r}; fields: {', '.join(self.fields)}")

    @property
    def t_s(self) -> NDArray[np.float64]:
        """The tlog stamps in seconds since the Unix epoch (float64)."""
        return np.multiply(self.timestamp_us, 1e-6, dtype=np.float64)


@dataclass(frozen=True)
class TlogStats:
    """What the reader found.

    ``bad_bytes_skipped`` counts bytes before, between or after valid records that belong to no
    valid record (``truncated_tail_bytes`` are the ones after the last valid record, counted
    separately and not in ``bad_bytes_skipped``). ``crc_failures`` counts packet-looking records
    (plausible stamp, magic, known message ID) in skipped regions whose CRC is wrong.
    ``unknown_message_ids`` counts records of IDs the dialect does not define (their CRC cannot
    be checked; they are accepted when they sit between valid records and end where another
    record starts); ``unknown_ids`` gives the count per ID.
    """

    bytes_total: int
    records_ok: int
    records_by_type: dict[str, int]
    mavlink1_records: int
    signed_records: int
    bad_bytes_skipped: int
    bad_regions: int
    crc_failures: int
    unknown_message_ids: int
    unknown_ids: dict[int, int]
    truncated_tail_bytes: int

    @property
    def clean(self) -> bool:
        """True when every byte of the file belongs to a valid record of a known type."""
        return (
            self.bad_bytes_skipped == 0
            and self.truncated_tail_bytes == 0
            and self.unknown_message_ids == 0
        )


@dataclass(frozen=True)
class TlogData:
    """Result of :func:`read_tlog`: per message type columns plus reading statistics."""

    path: Path
    messages: dict[str, MessageArrays]
    stats: TlogStats
    available_types: tuple[str, ...] = field(default=())
    """Every known message type present in the file (also the ones not decoded because
    ``message_types`` left them out)."""

    def __getitem__(self, name: str) -> MessageArrays:
        try:
            return self.messages[name]
        except KeyError:
            present = ", ".join(sorted(self.messages)) or "none"
            raise KeyError(
                f"{self.path.name} has no {name} messages (decoded: {present})"
            ) from None

    def __contains__(self, name: object) -> bool:
        return name in self.messages

    def get(self, name: str) -> MessageArrays | None:
        return self.messages.get(name)


# --------------------------------------------------------------------------------------------
# Reader: dialect tables
# --------------------------------------------------------------------------------------------

_STRUCT_TO_NUMPY = {
    "B": "u1", "b": "i1", "H": "u2", "h": "i2", "I": "u4", "i": "i4",
    "Q": "u8", "q": "i8", "f": "f4", "d": "f8", "c": "S1", "?": "u1",
}  # fmt: skip
_TOKEN = re.compile(r"(\d*)([A-Za-z?])")


@dataclass(frozen=True)
class _MsgSpec:
    msgid: int
    name: str
    crc_extra: int
    size: int  # full payload length (the unpacker's size)
    dtype: np.dtype[Any] | None  # wire-order structured dtype; None if it cannot be built
    fieldnames: tuple[str, ...]  # pymavlink's (declaration) order
    char_fields: frozenset[str]


def _build_spec(cls: Any) -> _MsgSpec:
    unpacker: struct.Struct = cls.unpacker
    fmt = unpacker.format
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    body = fmt.lstrip("<=")
    wire_names: list[str] = list(cls.ordered_fieldnames)
    tokens = _TOKEN.findall(body)
    dtype: np.dtype[Any] | None = None
    chars: set[str] = set()
    if len(tokens) == len(wire_names) and sorted(wire_names) == sorted(cls.fieldnames):
        descr: list[Any] = []
        for (count_s, code), name in zip(tokens, wire_names, strict=True):
            count = int(count_s) if count_s else 1
            if code == "s":
                descr.append((name, f"S{count}"))
                chars.add(name)
            elif code == "c":
                descr.append((name, "S1"))
                chars.add(name)
            elif count <= 1:  # pymavlink returns a scalar for a length-1 "array"
                descr.append((name, "<" + _STRUCT_TO_NUMPY[code]))
            else:
                descr.append((name, "<" + _STRUCT_TO_NUMPY[code], (count,)))
        candidate = np.dtype(descr)
        if candidate.itemsize == unpacker.size:
            dtype = candidate
    return _MsgSpec(
        msgid=int(cls.id),
        name=str(cls.msgname),
        crc_extra=int(cls.crc_extra),
        size=int(unpacker.size),
        dtype=dtype,
        fieldnames=tuple(cls.fieldnames),
        char_fields=frozenset(chars),
    )


@dataclass(frozen=True)
class _Dialect:
    specs: dict[int, _MsgSpec]
    by_name: dict[str, _MsgSpec]
    known: NDArray[np.bool_]  # indexed by msgid
    rank: NDArray[np.uint16]  # indexed by msgid: a dense 16-bit sort key per known ID
    crc_extra: NDArray[np.uint16]  # indexed by msgid


@lru_cache(maxsize=8)
def _dialect_tables(module: ModuleType) -> _Dialect:
    mavlink_map: dict[int, Any] = module.mavlink_map
    specs = {int(k): _build_spec(cls) for k, cls in mavlink_map.items()}
    size = max(specs) + 1 if specs else 1
    known = np.zeros(size, dtype=bool)
    extra = np.zeros(size, dtype=np.uint16)
    rank = np.zeros(size, dtype=np.uint16)
    for i, (msgid, spec) in enumerate(sorted(specs.items())):
        known[msgid] = True
        extra[msgid] = spec.crc_extra
        rank[msgid] = i
    return _Dialect(
        specs=specs,
        by_name={s.name: s for s in specs.values()},
        known=known,
        rank=rank,
        crc_extra=extra,
    )


def _default_dialect() -> ModuleType:
    from pymavlink.dialects.v20 import common

    return common


# --------------------------------------------------------------------------------------------
# Reader: CRC-16/MCRF4XX (x25), vectorised
# --------------------------------------------------------------------------------------------


def _crc_tables() -> tuple[NDArray[np.uint16], NDArray[np.uint16]]:
    """Byte table (reflected poly 0x8408) and a 16-bit table for two bytes per step.

    One byte: ``crc = (crc >> 8) ^ T8[(crc ^ b) & 0xFF]``. Because the update is linear and
    the register is 16 bits wide, two bytes ``b0, b1`` are ``crc = T16[crc ^ (b0 | b1 << 8)]``
    with ``T16[x]`` = two zero-byte steps from ``x``.
    """
    t8 = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        t8 = np.where(t8 & 1, (t8 >> 1) ^ 0x8408, t8 >> 1)
    t8_16 = t8.astype(np.uint16)
    x = np.arange(65536, dtype=np.uint32)
    for _ in range(2):
        x = (x >> 8) ^ t8[x & 0xFF]
    return t8_16, x.astype(np.uint16)


_T8, _T16 = _crc_tables()


def x25_crc(data: bytes | bytearray, crc_extra: int | None = None) -> int:
    """CRC-16/MCRF4XX of ``data`` (plus ``crc_extra`` if given), one packet, pure Python."""
    crc = 0xFFFF
    t8 = _T8
    for b in data:
        crc = (crc >> 8) ^ int(t8[(crc ^ b) & 0xFF])
    if crc_extra is not None:
        crc = (crc >> 8) ^ int(t8[(crc ^ crc_extra) & 0xFF])
    return crc


def _row_view(buf: NDArray[np.uint8], width: int) -> NDArray[Any]:
    """Element ``i`` is the ``width`` bytes from ``buf[i]`` (as one void item): gathering rows
    through it is a 1-D take, faster than fancy indexing a 2-D sliding window."""
    return np.ndarray((buf.shape[0] - width + 1,), dtype=f"V{width}", buffer=buf, strides=(1,))


_CRC_CHUNK = 16384  # rows per CRC chunk: the gathered rows stay in cache while the columns run


def _crc_check(
    buf: NDArray[np.uint8],
    starts: NDArray[np.int64],
    k: int,
    extra: NDArray[np.uint16],
) -> NDArray[np.bool_]:
    """For each start ``s``: does the CRC over ``buf[s : s + k]`` plus ``extra`` equal the
    little-endian CRC stored at ``buf[s + k : s + k + 2]``? Vectorised over the starts."""
    n = starts.shape[0]
    ok = np.empty(n, dtype=bool)
    width = (k + 3) & ~1  # the k bytes and the stored CRC, rounded up to whole 16-bit words
    windows = _row_view(buf, width)
    n_words = k // 2
    crc_all = np.empty(n, dtype=np.uint16)
    tmp_all = np.empty(min(n, _CRC_CHUNK), dtype=np.uint16)
    t16, t8 = _T16, _T8
    for a in range(0, n, _CRC_CHUNK):
        rows = windows[starts[a : a + _CRC_CHUNK]].view(np.uint8).reshape(-1, width)
        m = rows.shape[0]
        # Word columns contiguous: one pass per 16-bit column, all rows at once.
        words = np.ascontiguousarray(rows.view("<u2")[:, :n_words].T)
        crc = crc_all[a : a + m]
        crc[:] = 0xFFFF
        tmp = tmp_all[:m]
        for j in range(n_words):
            np.bitwise_xor(crc, words[j], out=tmp)
            np.take(t16, tmp, out=crc)
        if k & 1:
            crc[:] = (crc >> 8) ^ t8[(crc ^ rows[:, k - 1]) & 0xFF]
        crc[:] = (crc >> 8) ^ t8[(crc ^ extra[a : a + m]) & 0xFF]
        stored = rows[:, k].astype(np.uint16) | (rows[:, k + 1].astype(np.uint16) << 8)
        ok[a : a + m] = crc == stored
    return ok


# --------------------------------------------------------------------------------------------
# Reader: finding records
# --------------------------------------------------------------------------------------------


@dataclass
class _Candidates:
    """Plausible, complete packet starts (file order) with their decoded headers."""

    pos: NDArray[np.int64]
    end: NDArray[np.int64]
    ts: NDArray[np.uint64]
    msgid: NDArray[np.int64]
    plen: NDArray[np.uint8]
    v2: NDArray[np.bool_]
    signed: NDArray[np.bool_]
    chain_ok: NDArray[np.bool_]

    def take(self, idx: NDArray[Any]) -> _Candidates:
        return _Candidates(**{name: getattr(self, name)[idx] for name in _CANDIDATE_FIELDS})

    @staticmethod
    def concat(parts: list[_Candidates]) -> _Candidates:
        return _Candidates(
            **{n: np.concatenate([getattr(p, n) for p in parts]) for n in _CANDIDATE_FIELDS}
        )

    def __len__(self) -> int:
        return int(self.pos.shape[0])


_CANDIDATE_FIELDS = (
    "pos", "end", "ts", "msgid", "plen", "v2", "signed", "chain_ok",
)  # fmt: skip


_SCAN_CHUNK = 1 << 20  # bytes per compare pass: the boolean mask stays in cache


def _magic_positions(buf: NDArray[np.uint8], lo: int, hi: int) -> NDArray[np.int64]:
    """Every ``p`` in ``[lo, hi)`` with ``buf[p + 8] >= 0xFD`` (0xFF is filtered later)."""
    mask = np.empty(min(_SCAN_CHUNK, max(hi - lo, 0)), dtype=bool)
    found: list[NDArray[np.int64]] = []
    for a in range(lo, hi, _SCAN_CHUNK):
        b = min(hi, a + _SCAN_CHUNK)
        m = mask[: b - a]
        np.greater_equal(buf[a + 8 : b + 8], _MAGIC_V2, out=m)
        hits = np.flatnonzero(m)
        hits += a
        found.append(hits)
    return np.concatenate(found) if len(found) != 1 else found[0]


def _byte_view(buf: NDArray[np.uint8], offset: int, dtype: str) -> NDArray[Any]:
    """A view whose element ``i`` is the ``dtype`` value stored at byte ``offset + i``."""
    dt = np.dtype(dtype)
    count = buf.shape[0] - offset - dt.itemsize + 1
    return np.ndarray((count,), dtype=dt, buffer=buf, offset=offset, strides=(1,))


def _length_table() -> NDArray[np.int16]:
    """Record length (stamp to end of signature) by ``key = (magic & 3) << 16 | flags << 8 |
    len``; 0 for what cannot start a record (0xFF, MAVLink 2 with unknown incompat flags)."""
    key = np.arange(1 << 18)
    kind = key >> 16
    plen = key & 0xFF
    flags = (key >> 8) & 0xFF
    table = np.zeros(key.shape[0], dtype=np.int16)
    v1 = kind == (_MAGIC_V1 & 3)
    table[v1] = 16 + plen[v1]
    v2 = (kind == (_MAGIC_V2 & 3)) & (flags == 0)
    table[v2] = 20 + plen[v2]
    v2s = (kind == (_MAGIC_V2 & 3)) & (flags == 1)
    table[v2s] = 33 + plen[v2s]
    return table


_LENGTH = _length_table()
_IS_MAGIC = np.zeros(256, dtype=bool)
_IS_MAGIC[[_MAGIC_V1, _MAGIC_V2]] = True
_W = np.uint64(PLAUSIBLE_WINDOW_US)
_2W = np.uint64(2 * PLAUSIBLE_WINDOW_US)


def _close(a: NDArray[np.uint64], b: NDArray[np.uint64]) -> NDArray[np.bool_]:
    """|a - b| <= PLAUSIBLE_WINDOW_US for unsigned stamps (wrapping arithmetic)."""
    result: NDArray[np.bool_] = (a - b + _W) <= _2W
    return result


def _scan_block(buf: NDArray[np.uint8], lo: int, hi: int, n: int) -> _Candidates:
    """Candidates whose record starts in ``[lo, hi)`` of a file of ``n`` bytes.

    ``buf`` holds the file and at least ``_PAD`` zero bytes after it (read far enough past
    ``hi`` for every record starting before ``hi``).
    """
    top = min(hi, n - 15)  # the smallest record (MAVLink 1, empty payload) is 16 bytes
    if top <= lo:
        return _empty_candidates()
    pos = _magic_positions(buf, lo, top)
    # Bytes 8..11 of each candidate: magic, len, incompat flags (MAVLink 2), ...
    h = _byte_view(buf, 8, "<u4")[pos]
    length = _LENGTH[((h & 3) << 16) | ((h >> 8) & 0xFFFF)]
    end = pos + length
    valid = length > 0
    # The record after this one should start with a magic too (the zero padding past EOF
    # never does; a record ending exactly at EOF counts as followed).
    chain_ok = _IS_MAGIC[_byte_view(buf, 8, "u1")[end]]
    near_end = int(np.searchsorted(pos, n - _MAX_RECORD))
    if near_end < pos.shape[0]:
        tail_end = end[near_end:]
        chain_ok[near_end:] |= tail_end == n
        valid[near_end:] &= tail_end <= n
    chain_ok &= valid
    ts = _byte_view(buf, 0, ">u8")[pos].astype(np.uint64)

    # Anchors: chain-consistent candidates whose stamp agrees with the neighbouring
    # chain-consistent candidate before or after (false candidates have random stamps).
    c_idx = np.flatnonzero(chain_ok)
    if c_idx.shape[0] == 1:
        anchors = c_idx
    else:
        tc = ts[c_idx]
        agree = _close(tc[1:], tc[:-1])
        is_anchor = np.zeros(c_idx.shape[0], dtype=bool)
        is_anchor[1:] = agree
        is_anchor[:-1] |= agree
        anchors = c_idx[is_anchor]
    if anchors.shape[0] == 0:
        return _empty_candidates()
    # Every other valid candidate must have a stamp close to the nearest anchor before or after.
    keep_mask = valid.copy()
    keep_mask[anchors] = False
    rest = np.flatnonzero(keep_mask)
    if rest.shape[0]:
        j = np.searchsorted(anchors, rest)
        before = anchors[np.maximum(j - 1, 0)]
        after = anchors[np.minimum(j, anchors.shape[0] - 1)]
        t_rest = ts[rest]
        plausible = ((j > 0) & _close(t_rest, ts[before])) | (
            (j < anchors.shape[0]) & _close(t_rest, ts[after])
        )
        keep_mask[rest] = plausible
    keep_mask[anchors] = True
    keep = np.flatnonzero(keep_mask)
    if keep.shape[0] != pos.shape[0]:
        pos, end, h, ts, chain_ok = pos[keep], end[keep], h[keep], ts[keep], chain_ok[keep]
    v2 = (h & 0xFF) == _MAGIC_V2
    # MAVLink 2: the 24-bit ID is bytes 15..17; MAVLink 1 (rare): the ID is byte 13.
    msgid = _byte_view(buf, 15, "<u4")[pos].astype(np.int64)
    msgid &= 0xFFFFFF
    v1 = np.flatnonzero(~v2)
    if v1.shape[0]:
        msgid[v1] = buf[pos[v1] + 13]
    return _Candidates(
        pos=pos,
        end=end,
        ts=ts,
        msgid=msgid,
        plen=((h >> 8) & 0xFF).astype(np.uint8),
        v2=v2,
        signed=v2 & (((h >> 16) & 1) == 1),
        chain_ok=chain_ok,
    )


def _empty_candidates() -> _Candidates:
    i64 = np.zeros(0, dtype=np.int64)
    b = np.zeros(0, dtype=bool)
    return _Candidates(
        pos=i64, end=i64, ts=np.zeros(0, dtype=np.uint64), msgid=i64,
        plen=np.zeros(0, dtype=np.uint8), v2=b, signed=b, chain_ok=b,
    )  # fmt: skip


def _drop_overlaps(starts: NDArray[np.int64], ends: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Greedy in file order: keep a record unless it starts inside an earlier kept one.

    Vectorised where nothing overlaps; the sequential rule runs only inside runs of records
    that overlap (each run starts after everything before it has ended, so runs are
    independent).
    """
    n = starts.shape[0]
    keep = np.ones(n, dtype=bool)
    if n < 2:
        return keep
    reach = np.maximum.accumulate(ends)
    conflict = starts[1:] < reach[:-1]
    if not conflict.any():
        return keep
    run_start = np.flatnonzero(np.concatenate(([True], ~conflict)))
    run_len = np.diff(np.append(run_start, n))
    s_list = starts.tolist()
    e_list = ends.tolist()
    runs = run_len > 1
    for s, length in zip(run_start[runs].tolist(), run_len[runs].tolist(), strict=True):
        last_end = -1
        for j in range(s, s + length):
            if s_list[j] >= last_end:
                last_end = e_list[j]
            else:
                keep[j] = False
    return keep


def _inside(
    starts: NDArray[np.int64],
    ends: NDArray[np.int64],
    iv_start: NDArray[np.int64],
    iv_end: NDArray[np.int64],
) -> NDArray[np.bool_]:
    """Does ``[start, end)`` overlap one of the sorted, disjoint ``[iv_start, iv_end)``?"""
    if iv_start.shape[0] == 0:
        return np.zeros(starts.shape[0], dtype=bool)
    j = np.searchsorted(iv_start, starts, side="right") - 1  # last interval starting <= start
    jc = np.maximum(j, 0)
    overlaps_prev = (j >= 0) & (iv_end[jc] > starts)
    k = j + 1  # first interval starting after start
    kc = np.minimum(k, iv_start.shape[0] - 1)
    overlaps_next = (k < iv_start.shape[0]) & (iv_start[kc] < ends)
    result: NDArray[np.bool_] = overlaps_prev | overlaps_next
    return result


@dataclass
class _Index:
    """The valid records of a file (file order) and the counts behind :class:`TlogStats`."""

    path: Path
    buf: NDArray[np.uint8]
    n_bytes: int
    records: _Candidates  # CRC-checked records of known message types
    unknown: _Candidates  # accepted records of unknown message IDs
    crc_failures: int
    bad_bytes: int
    bad_regions: int
    tail_bytes: int


def _scan(
    path: str | os.PathLike[str],
    dialect: _Dialect,
    progress: Callable[[int, int], None] | None,
    block_size: int = 128 << 20,
) -> _Index:
    p = Path(path)
    if not p.exists():
        raise TlogError(f"{p}: no such file")
    if not p.is_file():
        raise TlogError(f"{p}: not a regular file")
    n = p.stat().st_size
    if n == 0:
        raise TlogError(f"{p}: empty file (0 bytes), no MAVLink records")
    buf = np.empty(n + _PAD, dtype=np.uint8)
    buf[n:] = 0
    view = memoryview(buf)  # type: ignore[arg-type]
    got = 0
    parts: list[_Candidates] = []
    with open(p, "rb", buffering=0) as f:
        for lo in range(0, n, block_size):
            hi = min(n, lo + block_size)
            want = min(n, hi + _MAX_RECORD + 16)
            while got < want:
                k = f.readinto(view[got : min(n, max(want, got + _READ_CHUNK))])
                if not k:
                    raise TlogError(f"{p}: file shrank while reading ({got} of {n} bytes)")
                got += k
            parts.append(_scan_block(buf, lo, hi, n))
            if progress is not None:
                progress(min(hi, n - 1), n)
    cand = _Candidates.concat(parts) if len(parts) > 1 else parts[0]

    # CRC check of every candidate with a known ID, grouped by CRC length.
    table = dialect.known
    in_table = cand.msgid < table.shape[0]
    known = np.zeros(len(cand), dtype=bool)
    known[in_table] = table[cand.msgid[in_table]]
    k_idx = np.flatnonzero(known)
    crc_ok = np.zeros(len(cand), dtype=bool)
    if k_idx.shape[0]:
        crc_len = cand.plen[k_idx].astype(np.uint16) + np.where(cand.v2[k_idx], 9, 5).astype(
            np.uint16
        )
        order = np.argsort(crc_len, kind="stable")  # radix sort for 16-bit keys
        sorted_len = crc_len[order]
        cuts = np.flatnonzero(np.diff(sorted_len)) + 1
        bounds = np.concatenate(([0], cuts, [order.shape[0]]))
        for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
            rows = k_idx[order[a:b]]
            extra = dialect.crc_extra[cand.msgid[rows]]
            crc_ok[rows] = _crc_check(buf, cand.pos[rows] + 9, int(sorted_len[a]), extra)

    valid_idx = np.flatnonzero(crc_ok)
    keep = _drop_overlaps(cand.pos[valid_idx], cand.end[valid_idx])
    valid_idx = valid_idx[keep]
    records = cand if valid_idx.shape[0] == len(cand) else cand.take(valid_idx)

    # Unknown IDs: accepted when they sit in a gap between valid records and end where another
    # packet starts (or at EOF); their CRC cannot be checked.
    u_idx = np.flatnonzero(~known & cand.chain_ok)
    if u_idx.shape[0]:
        u_idx = u_idx[~_inside(cand.pos[u_idx], cand.end[u_idx], records.pos, records.end)]
        u_idx = u_idx[_drop_overlaps(cand.pos[u_idx], cand.end[u_idx])]
    unknown = cand.take(u_idx)

    # Everything accepted, merged in file order, for the counts of skipped bytes.
    acc_start = np.concatenate((records.pos, unknown.pos))
    acc_end = np.concatenate((records.end, unknown.end))
    if unknown.pos.shape[0]:
        order = np.argsort(acc_start, kind="stable")
        acc_start, acc_end = acc_start[order], acc_end[order]
    failed = np.flatnonzero(known & ~crc_ok)
    crc_failures = int(
        np.count_nonzero(~_inside(cand.pos[failed], cand.pos[failed] + 1, acc_start, acc_end))
    )
    if acc_start.shape[0]:
        last_end = int(acc_end[-1])
        gaps = acc_start - np.concatenate(([0], acc_end[:-1]))
        bad_bytes = int(gaps.sum())
        bad_regions = int(np.count_nonzero(gaps))
    else:
        last_end = 0
        bad_bytes = 0
        bad_regions = 0
    return _Index(
        path=p,
        buf=buf,
        n_bytes=n,
        records=records,
        unknown=unknown,
        crc_failures=crc_failures,
        bad_bytes=bad_bytes,
        bad_regions=bad_regions,
        tail_bytes=n - last_end,
    )


def _no_valid_error(index: _Index) -> TlogError:
    detail = f"{index.n_bytes} bytes"
    if len(index.unknown):
        detail += f", {len(index.unknown)} packets of message IDs this dialect does not define"
    if index.crc_failures:
        detail += f", {index.crc_failures} packets with a bad CRC"
    return TlogError(f"{index.path}: no valid MAVLink packet found ({detail})")


# --------------------------------------------------------------------------------------------
# Reader: decoding
# --------------------------------------------------------------------------------------------


def _header_ids(
    buf: NDArray[np.uint8], rec: _Candidates
) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]]:
    """(sysid, compid, seq) per record: header bytes 4, 5, 3 (MAVLink 2) or 3, 4, 2 (v1)."""
    word = _byte_view(buf, 10, "<u8")[rec.pos]  # v1: seq at +10; v2: flags, compat, seq
    word >>= np.where(rec.v2, np.uint64(16), np.uint64(0))
    seq = (word & 0xFF).astype(np.uint8)
    sysid = ((word >> 8) & 0xFF).astype(np.uint8)
    compid = ((word >> 16) & 0xFF).astype(np.uint8)
    return sysid, compid, seq


def _decode_chars(column: NDArray[Any]) -> NDArray[np.str_]:
    """``char[]`` as pymavlink gives it: cut at the first NUL, ASCII with replacement."""
    width = max(1, column.dtype.itemsize)
    texts = [b.split(b"\x00", 1)[0].decode("ascii", errors="replace") for b in column.tolist()]
    return np.array(texts, dtype=f"U{width}")


def _decode_type(
    buf: NDArray[np.uint8], spec: _MsgSpec, rec: _Candidates
) -> dict[str, NDArray[Any]]:
    n = len(rec)
    if spec.dtype is None:
        raise TlogError(f"cannot build a numpy layout for {spec.name}")  # pragma: no cover
    if spec.size == 0:
        return {}
    starts = rec.pos + np.where(rec.v2, 18, 14)
    rows = _row_view(buf, spec.size)[starts].view(np.uint8).reshape(n, spec.size)
    shortest = int(rec.plen.min())
    if shortest < spec.size:
        # MAVLink 2 drops trailing zero bytes (and MAVLink 1 lacks extensions): zero-pad.
        # Only columns past the shortest payload can need it (uint8: payloads are <= 255 B).
        tail = rows[:, shortest:]
        cols = np.arange(shortest, spec.size, dtype=np.uint8)
        np.multiply(tail, cols[None, :] < rec.plen[:, None], out=tail)
    table = rows.view(spec.dtype).reshape(n)
    out: dict[str, NDArray[Any]] = {}
    for name in spec.fieldnames:
        column = table[name]
        if name in spec.char_fields:
            out[name] = _decode_chars(column)
        else:
            out[name] = column.astype(column.dtype.newbyteorder("="))
    return out


def _resolve_types(message_types: Iterable[str] | str | None, dialect: _Dialect) -> set[str] | None:
    if message_types is None:
        return None
    names = {message_types} if isinstance(message_types, str) else set(message_types)
    unknown = sorted(name for name in names if name not in dialect.by_name)
    if unknown:
        raise ValueError(f"message types not in the dialect: {', '.join(unknown)}")
    return names


def read_tlog(
    path: str | os.PathLike[str],
    message_types: Iterable[str] | str | None = None,
    progress: Callable[[int, int], None] | None = None,
    *,
    dialect: ModuleType | None = None,
) -> TlogData:
    """Read a .tlog into per message type columns (see :class:`MessageArrays`).

    ``message_types``: names to decode (e.g. ``{"ATTITUDE_QUATERNION", "ATTITUDE_TARGET"}``);
    all types when None. Every record is still CRC-checked and counted. ``progress`` is called
    as ``progress(bytes_done, bytes_total)`` while reading. ``dialect``: a pymavlink dialect
    module (``pymavlink.dialects.v20.common`` by default; ``ardupilotmega`` for ArduPilot logs).

    Raises :class:`TlogError` when the file is missing, empty or holds no valid packet, and
    ValueError for a message type the dialect does not define.
    """
    tables = _dialect_tables(dialect or _default_dialect())
    wanted = _resolve_types(message_types, tables)
    index = _scan(path, tables, progress)
    rec = index.records
    if len(rec) == 0:
        raise _no_valid_error(index)
    # Group by type with a radix sort on a 16-bit key (the rank of the ID among those present).
    order = np.argsort(tables.rank[rec.msgid], kind="stable")
    sorted_ids = rec.msgid[order]
    cuts = np.flatnonzero(np.diff(sorted_ids)) + 1
    bounds = np.concatenate(([0], cuts, [order.shape[0]])).tolist()
    messages: dict[str, MessageArrays] = {}
    by_type: dict[str, int] = {}
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        spec = tables.specs[int(sorted_ids[a])]
        by_type[spec.name] = b - a
        if wanted is not None and spec.name not in wanted:
            continue
        idx = order[a:b]
        sub = rec.take(idx)
        sysid, compid, seq = _header_ids(index.buf, sub)
        messages[spec.name] = MessageArrays(
            name=spec.name,
            msgid=spec.msgid,
            timestamp_us=sub.ts.astype(np.int64),
            record_index=idx.astype(np.int64),
            sysid=sysid,
            compid=compid,
            seq=seq,
            signed=sub.signed,
            fields=_decode_type(index.buf, spec, sub),
        )
    unknown_ids: dict[int, int] = {}
    if len(index.unknown):
        ids, counts = np.unique(index.unknown.msgid, return_counts=True)
        unknown_ids = dict(zip(ids.tolist(), counts.tolist(), strict=True))
    stats = TlogStats(
        bytes_total=index.n_bytes,
        records_ok=len(rec),
        records_by_type=dict(sorted(by_type.items())),
        mavlink1_records=int(np.count_nonzero(~rec.v2)),
        signed_records=int(np.count_nonzero(rec.signed)),
        bad_bytes_skipped=index.bad_bytes,
        bad_regions=index.bad_regions,
        crc_failures=index.crc_failures,
        unknown_message_ids=len(index.unknown),
        unknown_ids=unknown_ids,
        truncated_tail_bytes=index.tail_bytes,
    )
    if progress is not None:
        progress(index.n_bytes, index.n_bytes)
    return TlogData(
        path=Path(path),
        messages=dict(sorted(messages.items())),
        stats=stats,
        available_types=tuple(sorted(by_type)),
    )


def iter_tlog_packets(
    path: str | os.PathLike[str],
    *,
    include_unknown: bool = False,
    dialect: ModuleType | None = None,
) -> Iterator[tuple[int, bytes]]:
    """Yield ``(t_us, packet)`` for every valid record in file order: the tlog stamp (us since
    the Unix epoch) and the raw packet bytes (header to CRC, plus the signature if signed).

    Records of unknown message IDs (CRC not checkable) are included only with
    ``include_unknown``. Raises :class:`TlogError` like :func:`read_tlog`.
    """
    tables = _dialect_tables(dialect or _default_dialect())
    index = _scan(path, tables, None)
    if len(index.records) == 0:
        raise _no_valid_error(index)
    rec = index.records
    if include_unknown and len(index.unknown):
        rec = _Candidates.concat([rec, index.unknown])
        rec = rec.take(np.argsort(rec.pos, kind="stable"))
    data = index.buf
    for t_us, start, end in zip(rec.ts.tolist(), rec.pos.tolist(), rec.end.tolist(), strict=True):
        yield t_us, data[start + 8 : end].tobytes()
