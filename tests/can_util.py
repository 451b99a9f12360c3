"""Helpers shared by the CAN bus tests."""

from __future__ import annotations

import time

import can


def recv_all(bus: can.BusABC, n: int, timeout_s: float = 3.0) -> list[can.Message]:
    """Up to ``n`` frames from ``bus``, waiting at most ``timeout_s`` (s) in all."""
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(0.1)
        if msg is not None:
            out.append(msg)
    return out
