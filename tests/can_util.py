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


class BrokenBus(can.BusABC):
    """A python-can bus whose every send and receive fails (a link that went down)."""

    def __init__(self) -> None:
        super().__init__(channel="broken")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("link down")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("link down")
