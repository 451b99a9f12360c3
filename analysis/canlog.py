"""A python-can log of the CAN bus (.asc, .blf) -> decoded DroneCAN ESC traffic and a summary.

Reads the frames with :func:`protocol.canbus.read_can_log`, reassembles broadcast transfers with
:class:`protocol.dronecan.Reassembler` (esc.RawCommand, esc.Status, protocol.NodeStatus) and
keeps them as arrays. Times are the log's own stamps (s; python-can's .asc/.blf stamps are the
wall clock or relative to the start of measurement), not the vehicle's clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from protocol import dronecan
from protocol.canbus import read_can_log

Array = NDArray[np.float64]

CAN_SUFFIXES = (".asc", ".blf")


class CanLogError(ValueError):
    """The CAN log cannot be read (missing, empty, or not a python-can log)."""


@dataclass(frozen=True)
class EscSeries:
    """esc.Status of one ESC index: times s, rpm rev/min, voltage V, current A, temperature K,
    error count; ``nodes``: the source node IDs that reported it."""

    t: Array
    rpm: Array
    voltage: Array
    current: Array
    temperature: Array
    error_count: NDArray[np.int64]
    nodes: tuple[int, ...]


@dataclass(frozen=True)
class NodeSummary:
    """protocol.NodeStatus of one node: count, first/last time (s), last uptime (s), the
    health and mode values seen (DroneCAN codes) and the last ones."""

    node_id: int
    count: int
    t_first: float
    t_last: float
    uptime_s: int
    health_seen: tuple[int, ...]
    mode_seen: tuple[int, ...]
    health: int
    mode: int


@dataclass(frozen=True)
class CanLog:
    """Decoded ESC traffic of one CAN log."""

    path: Path
    frames: int
    t_command: Array  # s, one per RawCommand transfer
    commands: Array  # (n, k) motor commands 0..1 (NaN where a transfer had fewer than k)
    command_nodes: tuple[int, ...]
    esc: dict[int, EscSeries]
    nodes: dict[int, NodeSummary]
    counters: dronecan.RxCounters
    unparsed_frames: int = 0
    notes: tuple[str, ...] = field(default=())

    @property
    def command_rate_hz(self) -> float:
        if len(self.t_command) < 2:
            return 0.0
        span = float(self.t_command[-1] - self.t_command[0])
        return (len(self.t_command) - 1) / span if span > 0 else 0.0


def is_can_log(path: str | Path) -> bool:
    """True for the file types read here (by extension)."""
    return Path(path).suffix.lower() in CAN_SUFFIXES


def load_can_log(
    path: str | Path, progress: Callable[[int, int], None] | None = None
) -> CanLog:
    """Read and decode a python-can log.

    ``progress(frames_done, 0)`` is called every 10,000 frames (the total is not known).

    Raises:
        CanLogError: missing or empty file, or python-can cannot read it.
    """
    p = Path(path)
    if not p.is_file():
        raise CanLogError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise CanLogError(f"{p}: empty file")
    rx = dronecan.Reassembler(transfer_timeout_s=1.0)
    t_cmd: list[float] = []
    cmds: list[tuple[float, ...]] = []
    cmd_nodes: set[int] = set()
    esc: dict[int, list[tuple[float, int, float, float, float, int, int]]] = {}
    ns: dict[int, list[tuple[float, dronecan.NodeStatus]]] = {}
    frames = 0
    try:
        for msg in read_can_log(p):
            frames += 1
            if progress is not None and frames % 10_000 == 0:
                progress(frames, 0)
            done = rx.feed(
                msg.arbitration_id,
                bytes(msg.data),
                float(msg.timestamp),
                is_extended=bool(msg.is_extended_id),
                is_data_frame=not (msg.is_remote_frame or msg.is_error_frame),
            )
            if done is None:
                continue
            m = done.message
            if isinstance(m, dronecan.RawCommand):
                t_cmd.append(done.timestamp)
                cmds.append(m.to_unit())
                cmd_nodes.add(done.source_node_id)
            elif isinstance(m, dronecan.EscStatus):
                esc.setdefault(m.esc_index, []).append(
                    (done.timestamp, m.rpm, m.voltage, m.current, m.temperature,
                     m.error_count, done.source_node_id)
                )
            elif isinstance(m, dronecan.NodeStatus):
                ns.setdefault(done.source_node_id, []).append((done.timestamp, m))
    except (OSError, ValueError, EOFError, IndexError, KeyError) as exc:
        raise CanLogError(f"{p}: cannot read as a python-can log: {exc}") from exc
    if frames == 0:
        raise CanLogError(f"{p}: no CAN frames in the file (not a python-can .asc/.blf log?)")
    width = max((len(c) for c in cmds), default=0)
    commands = np.full((len(cmds), width), np.nan)
    for i, c in enumerate(cmds):
        commands[i, : len(c)] = c
    order = np.argsort(np.asarray(t_cmd, dtype=float), kind="stable")
    series: dict[int, EscSeries] = {}
    for idx, rows in sorted(esc.items()):
        a = np.asarray([r[:6] for r in rows], dtype=float)
        o = np.argsort(a[:, 0], kind="stable")
        a = a[o]
        series[idx] = EscSeries(
            t=a[:, 0], rpm=a[:, 1], voltage=a[:, 2], current=a[:, 3], temperature=a[:, 4],
            error_count=a[:, 5].astype(np.int64), nodes=tuple(sorted({r[6] for r in rows})),
        )
    nodes: dict[int, NodeSummary] = {}
    for nid, items in sorted(ns.items()):
        items.sort(key=lambda x: x[0])
        last = items[-1][1]
        nodes[nid] = NodeSummary(
            node_id=nid, count=len(items), t_first=items[0][0], t_last=items[-1][0],
            uptime_s=last.uptime_sec,
            health_seen=tuple(sorted({m.health for _, m in items})),
            mode_seen=tuple(sorted({m.mode for _, m in items})),
            health=last.health, mode=last.mode,
        )
    notes = []
    if not len(t_cmd):
        notes.append("no esc.RawCommand transfers")
    if not series:
        notes.append("no esc.Status transfers")
    return CanLog(
        path=p, frames=frames, t_command=np.asarray(t_cmd, dtype=float)[order],
        commands=commands[order], command_nodes=tuple(sorted(cmd_nodes)), esc=series,
        nodes=nodes, counters=rx.counters, notes=tuple(notes),
    )


_HEALTH = {0: "OK", 1: "WARNING", 2: "ERROR", 3: "CRITICAL"}
_MODE = {0: "OPERATIONAL", 1: "INITIALIZATION", 2: "MAINTENANCE", 3: "SOFTWARE_UPDATE",
         7: "OFFLINE"}


def format_can_summary(log: CanLog) -> str:
    """A readable summary: RawCommand count and rate, per-ESC rpm range, NodeStatus per node."""
    c = log.counters
    lines = [f"CAN log {log.path}: {log.frames} frames, {c.transfers} transfers decoded"
             f" ({c.rejected_frames} frames and {c.rejected_transfers} transfers rejected)"]
    if len(log.t_command):
        span = float(log.t_command[-1] - log.t_command[0])
        nodes = ", ".join(str(n) for n in log.command_nodes)
        lines.append(
            f"  esc.RawCommand: {len(log.t_command)} over {span:.2f} s "
            f"of the log's clock ({log.command_rate_hz:.1f} Hz) from node {nodes}, "
            f"{log.commands.shape[1]} ESCs"
        )
        lo = np.nanmin(log.commands, axis=0)
        hi = np.nanmax(log.commands, axis=0)
        for i in range(log.commands.shape[1]):
            lines.append(f"    cmd[{i}]: {lo[i]:.3f} .. {hi[i]:.3f}")
    if log.esc:
        lines.append("  esc.Status per ESC index:")
        for idx, s in log.esc.items():
            nodes = ", ".join(str(n) for n in s.nodes)
            lines.append(
                f"    ESC {idx} (node {nodes}): {len(s.t)} reports, rpm {s.rpm.min():.0f} .. "
                f"{s.rpm.max():.0f}, {s.voltage.min():.1f}..{s.voltage.max():.1f} V, "
                f"errors {int(s.error_count.max())}"
            )
    if log.nodes:
        lines.append("  NodeStatus per node:")
        for n in log.nodes.values():
            span = n.t_last - n.t_first
            rate = (n.count - 1) / span if span > 0 else 0.0
            seen = "/".join(_HEALTH.get(h, str(h)) for h in n.health_seen)
            lines.append(
                f"    node {n.node_id}: {n.count} ({rate:.2f} Hz), uptime {n.uptime_s} s, "
                f"health {_HEALTH.get(n.health, n.health)} (seen {seen}), "
                f"mode {_MODE.get(n.mode, n.mode)}"
            )
    for note in log.notes:
        lines.append(f"  note: {note}")
    return "\n".join(lines)


def can_summary_dict(log: CanLog) -> dict[str, object]:
    """The summary as JSON-ready values."""
    return {
        "path": str(log.path),
        "frames": log.frames,
        "transfers": log.counters.transfers,
        "rejected_frames": log.counters.rejected_frames,
        "rejected_transfers": log.counters.rejected_transfers,
        "raw_command_count": int(len(log.t_command)),
        "raw_command_rate_hz": log.command_rate_hz,
        "raw_command_nodes": list(log.command_nodes),
        "esc": {
            str(i): {
                "reports": int(len(s.t)),
                "rpm_min": float(s.rpm.min()),
                "rpm_max": float(s.rpm.max()),
                "nodes": list(s.nodes),
                "error_count": int(s.error_count.max()),
            }
            for i, s in log.esc.items()
        },
        "nodes": {
            str(n.node_id): {
                "count": n.count, "uptime_s": n.uptime_s, "health": n.health, "mode": n.mode,
                "health_seen": list(n.health_seen),
            }
            for n in log.nodes.values()
        },
        "notes": list(log.notes),
    }
