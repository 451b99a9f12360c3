#!/usr/bin/env python3
"""A lossy UDP proxy for loopback links: loss, duplication, reordering and jitter, seeded.

It binds ``--listen`` (127.0.0.1 only) and forwards every datagram from a client to
``--target``, and every datagram from the target back to the client that spoke last. Put it
between the flight controller and the simulator::

    python -m sitl --link udpin:127.0.0.1:4560 ...
    python tools/lossy_proxy.py --listen 4561 --target 4560 --loss 10 --dup 5 --reorder 5 \\
        --jitter-ms 20 --seed 1 --duration 60
    python -m fc --sim udpout:127.0.0.1:4561 ...

Faults (each datagram, each direction, independently; drawn from one seeded
``numpy.random.Generator``, so a run's fault pattern is reproducible by ``--seed``):

- ``--loss P``: drop with probability P %.
- ``--dup P``: send twice with probability P % (the copy after a further random delay).
- ``--reorder P``: with probability P % hold the datagram back by ``--reorder-ms`` (default 5 ms)
  so that the ones behind it overtake it.
- ``--jitter-ms J``: delay each datagram by a uniform random 0..J ms (this also reorders).
- ``--drop-first-after N``/``--drop-count K``: drop datagrams N+1..N+K of each direction
  (a deterministic burst, for lockstep tests).

It runs for ``--duration`` seconds of wall clock (or until SIGINT/SIGTERM), then writes its
counters as JSON to ``--stats FILE`` (and stdout) and exits 0.
"""

from __future__ import annotations

import argparse
import heapq
import json
import select
import signal
import socket
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType

import numpy as np

Address = tuple[str, int]
LOOPBACK = "127.0.0.1"


@dataclass(frozen=True)
class Faults:
    """Fault probabilities as fractions in [0, 1] and delays in seconds."""

    loss: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.005
    jitter_s: float = 0.0
    burst_after: int = -1  # drop datagrams burst_after+1 .. burst_after+burst_count (per direction)
    burst_count: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "dup", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a percentage 0..100")
        if self.reorder_s < 0 or self.jitter_s < 0:
            raise ValueError("delays must be >= 0")


@dataclass
class DirectionStats:
    received: int = 0
    forwarded: int = 0  # datagrams sent (copies included)
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0


@dataclass
class ProxyStats:
    up: DirectionStats = field(default_factory=DirectionStats)  # client -> target
    down: DirectionStats = field(default_factory=DirectionStats)  # target -> client
    no_client: int = 0  # datagrams from the target before any client spoke
    send_errors: int = 0
    wall_s: float = 0.0


class LossyProxy:
    """The proxy: `open()` binds, `run()` forwards until the deadline or `stop()`.

    Args:
        listen_port: local port to bind on 127.0.0.1 (0 = any free port, see `port`).
        target: where client datagrams go (must be loopback).
        faults: what to do to each datagram.
        rng: the generator that draws every fault.
    """

    def __init__(
        self, listen_port: int, target: Address, faults: Faults, rng: np.random.Generator
    ) -> None:
        if not target[0].startswith("127."):
            raise ValueError("the proxy forwards to loopback addresses only")
        self.listen_port = listen_port
        self.target = target
        self.faults = faults
        self.rng = rng
        self.stats = ProxyStats()
        self.client: Address | None = None
        self.sock: socket.socket | None = None
        self._queue: list[tuple[float, int, bytes, Address]] = []
        self._n = 0
        self._stop = False

    def open(self) -> LossyProxy:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((LOOPBACK, self.listen_port))
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock = s
        return self

    @property
    def port(self) -> int:
        assert self.sock is not None
        return int(self.sock.getsockname()[1])

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def stop(self, *_args: object) -> None:
        self._stop = True

    def _schedule(self, data: bytes, dest: Address, st: DirectionStats, now: float) -> None:
        f = self.faults
        rng = self.rng
        st.received += 1
        # One draw per fault per datagram, always in the same order: reproducible by seed.
        u_loss, u_dup, u_reo, u_jit, u_jit2 = rng.random(5)
        if f.burst_after >= 0 and f.burst_after < st.received <= f.burst_after + f.burst_count:
            st.dropped += 1
            return
        if u_loss < f.loss:
            st.dropped += 1
            return
        delay = u_jit * f.jitter_s
        if u_reo < f.reorder:
            delay += f.reorder_s
            st.reordered += 1
        if delay > 0:
            st.delayed += 1
        self._push(now + delay, data, dest)
        if u_dup < f.dup:
            st.duplicated += 1
            self._push(now + delay + u_jit2 * max(f.jitter_s, 0.001), data, dest)

    def _push(self, t: float, data: bytes, dest: Address) -> None:
        self._n += 1
        heapq.heappush(self._queue, (t, self._n, data, dest))

    def _release(self, now: float) -> None:
        q = self._queue
        sock = self.sock
        assert sock is not None
        while q and q[0][0] <= now:
            _, _, data, dest = heapq.heappop(q)
            try:
                sock.sendto(data, dest)
            except OSError:
                self.stats.send_errors += 1
                continue
            if dest == self.target:
                self.stats.up.forwarded += 1
            else:
                self.stats.down.forwarded += 1

    def run(self, duration_s: float | None = None) -> ProxyStats:
        sock = self.sock
        assert sock is not None, "open() first"
        start = time.monotonic()
        deadline = None if duration_s is None else start + duration_s
        while not self._stop:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            self._release(now)
            timeout = 0.05
            if self._queue:
                timeout = max(0.0, min(timeout, self._queue[0][0] - now))
            try:
                ready, _, _ = select.select([sock], [], [], timeout)
            except InterruptedError:
                continue
            if not ready:
                continue
            now = time.monotonic()
            for _ in range(256):
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:
                    continue  # ICMP from a send to a closed port (a peer restarting)
                if addr == self.target:
                    if self.client is None:
                        self.stats.no_client += 1
                        continue
                    self._schedule(data, self.client, self.stats.down, now)
                else:
                    self.client = addr
                    self._schedule(data, self.target, self.stats.up, now)
        self.stats.wall_s = time.monotonic() - start
        return self.stats


def _port_or_addr(text: str) -> Address:
    host, _, port = text.rpartition(":")
    return (host or LOOPBACK, int(port))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", required=True, help="[127.0.0.1:]PORT to bind (loopback only)")
    p.add_argument("--target", required=True, help="[127.0.0.1:]PORT to forward to")
    p.add_argument("--loss", type=float, default=0.0, help="drop probability, %% (default 0)")
    p.add_argument("--dup", type=float, default=0.0, help="duplicate probability, %% (default 0)")
    p.add_argument("--reorder", type=float, default=0.0, help="hold-back probability, %%")
    p.add_argument("--reorder-ms", type=float, default=5.0, help="hold-back delay, ms (default 5)")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="uniform 0..J ms delay")
    p.add_argument("--drop-first-after", type=int, default=-1, metavar="N",
                   help="drop a burst of datagrams after the first N of each direction")
    p.add_argument("--drop-count", type=int, default=0, metavar="K", help="burst length")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault generator")
    p.add_argument("--duration", type=float, default=None, help="exit after S wall seconds")
    p.add_argument("--stats", type=Path, default=None, help="write the counters here (JSON)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        listen = _port_or_addr(args.listen)
        target = _port_or_addr(args.target)
        if listen[0] != LOOPBACK:
            raise ValueError("--listen must be on 127.0.0.1")
        faults = Faults(
            loss=args.loss / 100.0,
            dup=args.dup / 100.0,
            reorder=args.reorder / 100.0,
            reorder_s=args.reorder_ms / 1000.0,
            jitter_s=args.jitter_ms / 1000.0,
            burst_after=args.drop_first_after,
            burst_count=args.drop_count,
        )
        proxy = LossyProxy(listen[1], target, faults, np.random.default_rng(args.seed)).open()
    except (ValueError, OSError) as exc:
        print(f"lossy_proxy: {exc}", file=sys.stderr)
        return 2

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        proxy.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        stats = proxy.run(args.duration)
    finally:
        proxy.close()
    text = json.dumps(asdict(stats), indent=1)
    if args.stats is not None:
        tmp = args.stats.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(args.stats)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
