"""The live view's server: follows (or replays) a tlog and serves one page on 127.0.0.1.

Plain HTTP from the standard library, no package to install: ``GET /`` is the page
(``view/page.html``, self-contained, drawn on 2-D canvases), ``GET /data?since=N`` the samples
after number N and the latest state as JSON. The page polls it ten times a second; in a
replay the first answer carries every sample and the page scrubs them with a time slider.

Live, the server reads the flight controller's tlog as it grows (every 50 ms): the view adds
no socket, no stream and no work to the flight controller or the simulator, only the reading
and the decoding of at most 50 samples per simulated second in this process.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import asdict
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

from view.follow import TlogFollower
from view.telemetry import COLUMNS, SAMPLE_PERIOD_S, TelemetryModel

log = logging.getLogger(__name__)

PAGE = Path(__file__).with_name("page.html")
POLL_S = 0.05
MAX_REPLAY_SAMPLES = 60_000


BYTES_PER_SIM_S = 60_000
"""About what our flight controller's tlog grows by per simulated second (87 kB measured for
the default demo; taken low, so a replay errs toward fewer samples)."""


def replay_period_s(tlog: Path) -> float:
    """The sample period for a replay of ``tlog``: 20 ms, longer for a log so long that it
    would give more than :data:`MAX_REPLAY_SAMPLES` samples (estimated from its size)."""
    try:
        size = tlog.stat().st_size
    except OSError:
        return SAMPLE_PERIOD_S
    return max(SAMPLE_PERIOD_S, size / BYTES_PER_SIM_S / MAX_REPLAY_SAMPLES)


def serve_until_interrupted() -> None:
    """Block until Ctrl-C (SIGINT) or SIGTERM, both turned into KeyboardInterrupt (also when
    the shell that started us ignores SIGINT, as it does for background jobs)."""
    import signal

    def stop(_sig: int, _frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    while True:
        time.sleep(3600)


class ViewError(OSError):
    """The view cannot start (port in use, page missing, log unreadable)."""


class ViewServer:
    """Serve the view of ``tlog`` on ``host:port`` (0: a free port).

    ``follow``: read the file as it grows (a live flight) instead of once (a replay).
    ``rate_max_dps``: the flight controller's body-rate limit, drawn on the rate plot (the
    parameter ATT_RATE_MAX, when the log holds a PARAM_VALUE of it, wins). ``title``: shown
    on the page (the scenario or the log's name). Open with :meth:`start`, close with
    :meth:`stop`.
    """

    def __init__(
        self,
        tlog: str | Path,
        *,
        follow: bool = True,
        host: str = "127.0.0.1",
        port: int = 0,
        rate_max_dps: float | None = None,
        title: str = "",
        vehicle_system: int = 1,
    ) -> None:
        self.tlog = Path(tlog)
        self.follow = follow
        self.host = host
        self.port = port
        self.rate_max_dps = rate_max_dps
        self.title = title or self.tlog.name
        self.model = TelemetryModel(
            vehicle_system=vehicle_system, max_samples=3000 if follow else None,
            sample_period_s=SAMPLE_PERIOD_S if follow else replay_period_s(self.tlog),
        )
        self.lock = threading.Lock()
        self.requests = 0
        self._stop = threading.Event()
        self._httpd: ThreadingHTTPServer | None = None
        self._threads: list[threading.Thread] = []
        self._follower = TlogFollower(self.tlog, self.model, self.lock)
        self._history: deque[tuple[float, float]] = deque(maxlen=int(3.0 / POLL_S))
        self.finished = False  # replay: the whole file has been read
        self.page_polled = threading.Event()  # a page asked for data at least once
        #: the flight runs in lockstep (told to the page, which then refreshes within a CPU
        #: budget instead of at 10 Hz: there the browser takes CPU from the flight itself)
        self.lockstep = False

    @property
    def url(self) -> str:
        assert self._httpd is not None, "start() first"
        return f"http://{self.host}:{self._httpd.server_address[1]}/"

    def start(self) -> ViewServer:
        """Bind the port and start reading. Raises ViewError."""
        if not PAGE.is_file():
            raise ViewError(f"the view's page is missing: {PAGE}")
        if not self.follow:
            self._read_available()
            self.finished = True
            if not self.model.samples:
                raise ViewError(f"{self.tlog}: no attitude samples to show (is it a tlog?)")
        server = self

        class Handler(_Handler):
            view = server

        if not 0 <= self.port <= 65535:
            raise ViewError(f"cannot serve the view on port {self.port}: a TCP port is 0..65535")
        try:
            self._httpd = ThreadingHTTPServer((self.host, self.port), Handler)
        except OSError as exc:
            raise ViewError(
                f"cannot serve the view on {self.host}:{self.port}: {exc.strerror or exc}"
            ) from None
        self._httpd.daemon_threads = True
        t = threading.Thread(target=self._httpd.serve_forever, name="view-http", daemon=True)
        t.start()
        self._threads.append(t)
        if self.follow:
            r = threading.Thread(target=self._follow, name="view-tlog", daemon=True)
            r.start()
            self._threads.append(r)
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []

    # -- reading -------------------------------------------------------------------------------
    def _read_available(self) -> int:
        """Feed what the file has beyond the last offset; returns the records fed."""
        if not self.follow and not self.tlog.is_file():
            raise ViewError(f"{self.tlog}: no such file")
        try:
            return self._follower.poll()
        except OSError as exc:
            raise ViewError(f"cannot read {self.tlog}: {exc.strerror or exc}") from None

    def to_replay(self) -> None:
        """The flight is over: stop following, read the whole log again into an unbounded
        model, and answer as a replay (an open page reloads its data and shows the slider)."""
        self._stop.set()
        for t in [t for t in self._threads if t.name == "view-tlog"]:
            t.join(timeout=2.0)
        model = TelemetryModel(vehicle_system=self.model.vehicle_system, max_samples=None,
                               sample_period_s=replay_period_s(self.tlog))
        follower = TlogFollower(self.tlog, model, threading.Lock())
        try:
            follower.poll()
        except OSError as exc:
            log.error("view: cannot re-read %s: %s", self.tlog, exc)
            return
        with self.lock:
            self.model = model
            self._follower = follower
            self.follow = False
            self.finished = True

    def speed(self) -> float | None:
        """Simulated seconds per wall second over the last few seconds (None: unknown)."""
        h = self._history
        if len(h) < 2 or h[-1][0] - h[0][0] < 0.5:
            return None
        return (h[-1][1] - h[0][1]) / (h[-1][0] - h[0][0])

    def _follow(self) -> None:
        while not self._stop.wait(POLL_S):
            self._history.append((time.monotonic(), self.model.frame.t))
            try:
                self._read_available()
            except ViewError as exc:
                log.error("%s", exc)
                return

    # -- answers -------------------------------------------------------------------------------
    def snapshot(self, since: int) -> dict[str, Any]:
        """What ``/data?since=N`` answers (see the module doc)."""
        m = self.model
        with self.lock:
            samples = m.samples_since(since)
            rate_max = m.params.get("ATT_RATE_MAX", self.rate_max_dps)
            frame = asdict(m.frame)
            obj = {
                "mode": "live" if self.follow else "replay",
                "title": self.title,
                "columns": list(COLUMNS),
                "seq": m.seq,
                "samples": samples,
                "frame": frame,
                "link": m.link_health(),
                "gcs": m.ground_stations(time.monotonic()),
                "statustext": [list(s) for s in m.statustexts],
                "rate_max_dps": rate_max,
                "records": m.records,
                "speed": self.speed() if self.follow else None,
                "lockstep": self.lockstep,
            }
        return obj


def _finite(v: Any) -> Any:
    """JSON-safe: non-finite floats become None, recursively."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


def answer_json(obj: Any) -> str:
    """``obj`` as JSON with every non-finite float as null: the text ``_finite`` then
    ``json.dumps`` give, without walking every number in Python when there is none (the
    usual case: one walk cost more than the encoding of a lockstep answer's samples)."""
    try:
        return json.dumps(obj, allow_nan=False)
    except ValueError:  # a NaN or an infinity somewhere
        return json.dumps(_finite(obj), allow_nan=False)


class _Handler(BaseHTTPRequestHandler):
    view: ViewServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base's name
        log.debug("view: " + format, *args)

    def _send(self, body: bytes, ctype: str, code: int = 200) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:  # noqa: N802 - the base's name
        url = urlparse(self.path)
        self.view.requests += 1
        try:
            if url.path in ("/", "/index.html"):
                self._send(PAGE.read_bytes(), "text/html; charset=utf-8")
            elif url.path == "/data":
                self.view.page_polled.set()
                qs = parse_qs(url.query)
                try:
                    since = int(qs.get("since", ["0"])[0])
                except ValueError:
                    self._send(b'{"error": "since must be an integer"}', "application/json", 400)
                    return
                body = answer_json(self.view.snapshot(since))
                self._send(body.encode(), "application/json")
            elif url.path == "/favicon.ico":
                self._send(b"", "image/x-icon", 204)
            else:
                self._send(b"not found", "text/plain", 404)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the page went away mid-answer
