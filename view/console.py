"""Progress on the console, from the same telemetry model as the page.

:class:`StatusLine`: one line (mode, armed, attitude, target, link, ground stations heard)
for ``--gcs``; on a terminal it is rewritten in place, elsewhere a line is printed when
something in it changes (and every :data:`QUIET_REPEAT_S`). :class:`StepAnnouncer`: one line
per attitude step of a scenario, written when the step is over (its axis, target, and when the
error last left the 2-degree band). Both only format; the caller writes the text.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from analysis.report import step_axis_name, target_text
from view.follow import TlogFollower
from view.telemetry import COLUMNS, TelemetryModel, angle_deg

BAND_DEG = 2.0
QUIET_REPEAT_S = 30.0
MIN_STEP_DEG = 0.5

_I = {c: i for i, c in enumerate(COLUMNS)}


def euler_deg(q: Sequence[float]) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) in degrees of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def attitude_text(q: Sequence[float]) -> str:
    r, p, y = euler_deg(q)
    return f"roll {r:6.1f} pitch {p:6.1f} yaw {y:6.1f}"


def gcs_text(stations: list[str]) -> str:
    return ", ".join(stations) if stations else "none"


class StatusLine:
    """The ``--gcs`` status line of ``model`` (see the module doc)."""

    def __init__(self, model: TelemetryModel, tty: bool) -> None:
        self.model = model
        self.tty = tty
        self._last_key: tuple[object, ...] | None = None
        self._last_print = -math.inf

    def text(self, t_wall: float) -> str:
        m = self.model
        f = m.frame
        stations = m.ground_stations(t_wall)
        return (
            f"{f.mode} {'ARMED' if f.armed else 'disarmed'} | t {f.t:7.1f} s | "
            f"attitude {attitude_text(f.q)} | target {attitude_text(f.q_target)} | "
            f"link {m.link_health()} | ground stations: {gcs_text(stations)}"
        )

    def update(self, t_wall: float) -> str | None:
        """The text to write now, or None. On a terminal: ``\\r`` + the line every call;
        elsewhere a full line when mode, armed state, link or the stations change."""
        text = self.text(t_wall)
        if self.tty:
            return "\r\x1b[2K" + text
        m = self.model
        key = (m.frame.mode, m.frame.armed, m.link_health(), tuple(m.ground_stations(t_wall)))
        if key != self._last_key or t_wall - self._last_print >= QUIET_REPEAT_S:
            self._last_key = key
            self._last_print = t_wall
            return text + "\n"
        return None


@dataclass
class _Step:
    number: int
    t_start: float
    q_from: tuple[float, ...]
    q_to: tuple[float, ...]
    last_outside: float  # last sample time with the error outside the band


class StepAnnouncer:
    """One line per step of ``model``'s target (a change of more than
    :data:`MIN_STEP_DEG`), written when the next step begins or at :meth:`finish`."""

    def __init__(self, model: TelemetryModel) -> None:
        self.model = model
        self._seq = 0
        self._target: tuple[float, ...] | None = None
        self._step: _Step | None = None
        self._count = 0

    def _line(self, s: _Step, t_end: float) -> str:
        size = angle_deg(s.q_from, s.q_to)
        settle = s.last_outside - s.t_start
        within = (
            f"within {BAND_DEG:g} deg after {settle:.2f} s"
            if s.last_outside < t_end - 0.1
            else f"NOT within {BAND_DEG:g} deg by {t_end - s.t_start:.2f} s"
        )
        return (
            f"step {s.number} at {s.t_start:6.2f} s: {step_axis_name(s.q_from, s.q_to):<7} "
            f"{size:5.1f} deg to {target_text(s.q_to)}; {within}"
        )

    def poll(self) -> list[str]:
        """Lines for the steps that ended since the last call."""
        m = self.model
        rows = m.samples_since(self._seq)
        self._seq = m.seq
        out = []
        for row in rows:
            t = row[_I["t"]]
            qt = tuple(row[_I["tw"] : _I["tz"] + 1])
            if self._target is None:
                self._target = qt
            elif angle_deg(self._target, qt) > MIN_STEP_DEG:
                if self._step is not None:
                    out.append(self._line(self._step, t))
                self._count += 1
                self._step = _Step(self._count, t, self._target, qt, t)
                self._target = qt
            if self._step is not None and row[_I["err_deg"]] > BAND_DEG and row[_I["armed"]]:
                self._step.last_outside = t
        return out

    def finish(self) -> list[str]:
        """The line of the last step (call after the flight)."""
        out = self.poll()
        if self._step is not None:
            out.append(self._line(self._step, self.model.frame.t))
            self._step = None
        return out


class ConsoleProgress:
    """What the launcher shows while it runs: the status line (``gcs`` mode) or one line per
    step (a scenario), written to ``stream``. Follows ``tlog`` itself, or reads ``model``
    (under ``lock``) when the view already follows it. Call :meth:`tick` often (it reads at
    most every :data:`READ_PERIOD_S`) and :meth:`finish` at the end."""

    READ_PERIOD_S = 0.25

    def __init__(self, tlog: str | Path, gcs: bool, stream: TextIO,
                 model: TelemetryModel | None = None, lock: threading.Lock | None = None) -> None:
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.lock = lock or threading.Lock()
        self.follower: TlogFollower | None = None
        if model is None:
            model = TelemetryModel(console=True)  # decodes only what it shows
            self.follower = TlogFollower(tlog, model, self.lock)
        self.model = model
        self.status = StatusLine(model, self.tty) if gcs else None
        self.steps = None if gcs else StepAnnouncer(model)
        self._next = 0.0
        self._dirty = False  # a status line without its newline is on the terminal
        self.enabled = True

    def tick(self, t_wall: float | None = None) -> None:
        now = time.monotonic() if t_wall is None else t_wall
        if now < self._next or not self.enabled:
            return
        self._next = now + self.READ_PERIOD_S
        try:
            if self.follower is not None:
                self.follower.poll()
        except OSError:
            return  # the log is the flight controller's; its own errors say more
        with self.lock:
            if self.status is not None:
                text = self.status.update(now)
                if text:
                    self._write(text)
                    self._dirty = self.tty
            elif self.steps is not None:
                for line in self.steps.poll():
                    self._write(line + "\n")

    def finish(self) -> None:
        """Read the rest; the last step's line; end the status line."""
        if not self.enabled:
            return
        try:
            if self.follower is not None:
                self.follower.poll()
        except OSError:
            pass
        with self.lock:
            if self.steps is not None:
                for line in self.steps.finish():
                    self._write(line + "\n")
        self.end_line()

    def end_line(self) -> None:
        """Close a status line rewritten in place, before other output."""
        if self._dirty:
            self._write("\n")
            self._dirty = False

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):
            pass
