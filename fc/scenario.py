"""Scenarios: small TOML files of timed attitude targets, thrust, arm and disarm.

A scenario is flown by the flight controller on simulation time, so it runs the same in real
time and in lockstep at any speed. Format::

    name = "default demo"
    description = "..."
    duration_s = 20.0          # optional; default: last event + settle_s
    settle_s = 2.0             # optional: how long after the last event the run ends
    thrust = 0.52              # optional: collective for every event that gives none
                               # (omitted: hover thrust compensated for tilt)

    [[event]]
    t = 0.5                    # s of simulation time from the first telemetry; events in
                               # time order (an event before the one above is refused)
    arm = true

    [[event]]
    t = 1.0
    euler_deg = [30, 0, 0]     # roll, pitch, yaw (deg, ZYX: roll and yaw in [-180, 180],
                               # pitch in [-90, 90]); or q = [w, x, y, z]
    thrust = 0.52              # optional, fraction of max total thrust; omitted = hover

    [[event]]
    t = 9.0
    disarm = true
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geometry import quaternion as qm
from protocol.tomlfile import read_toml

SCENARIOS_DIR = Path(__file__).resolve().parent.parent / "scenarios"


class ScenarioError(ValueError):
    """A scenario file is missing or invalid; the message names the file and the problem."""


@dataclass(frozen=True)
class ScenarioEvent:
    """One timed action. ``q`` is None when the event sets no target."""

    t: float  # s of simulation time since the scenario started
    q: qm.Quat | None = None
    thrust: float | None = None  # fraction of max total thrust; None = hover compensation
    arm: bool = False
    disarm: bool = False


@dataclass(frozen=True)
class Scenario:
    name: str
    events: tuple[ScenarioEvent, ...]
    duration_s: float
    description: str = ""
    thrust: float | None = None  # default collective (fraction); None = hover compensation

    def targets(self) -> list[ScenarioEvent]:
        """Events that set an attitude target, in time order."""
        return [e for e in self.events if e.q is not None]


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{where}: expected a number, got {value!r}")
    f = float(value)
    if not math.isfinite(f):
        raise ScenarioError(f"{where}: must be finite, got {value!r}")
    return f


def _vector(value: Any, n: int, where: str) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise ScenarioError(f"{where}: expected a list of {n} numbers, got {value!r}")
    return [_number(v, where) for v in value]


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a parsed TOML table into a `Scenario`.

    Raises:
        ScenarioError: naming the event and field at fault.
    """
    known = {"name", "description", "duration_s", "settle_s", "thrust", "event"}
    unknown = set(data) - known
    if unknown:
        raise ScenarioError(f"{source}: unknown key(s) {sorted(unknown)}")
    raw_events = data.get("event")
    if not isinstance(raw_events, list) or not raw_events:
        raise ScenarioError(f"{source}: needs at least one [[event]]")
    events: list[ScenarioEvent] = []
    for i, ev in enumerate(raw_events):
        where = f"{source}: event {i + 1}"
        if not isinstance(ev, dict):
            raise ScenarioError(f"{where}: must be a table")
        extra = set(ev) - {"t", "euler_deg", "q", "thrust", "arm", "disarm"}
        if extra:
            raise ScenarioError(f"{where}: unknown key(s) {sorted(extra)}")
        if "t" not in ev:
            raise ScenarioError(f"{where}: missing 't' (s)")
        t = _number(ev["t"], f"{where} t")
        if t < 0:
            raise ScenarioError(f"{where}: t must be >= 0, got {t}")
        q: qm.Quat | None = None
        if "euler_deg" in ev and "q" in ev:
            raise ScenarioError(f"{where}: give euler_deg or q, not both")
        if "euler_deg" in ev:
            r, p, y = _vector(ev["euler_deg"], 3, f"{where} euler_deg")
            for label, v, lim in (("roll", r, 180.0), ("pitch", p, 90.0), ("yaw", y, 180.0)):
                if not -lim <= v <= lim:
                    raise ScenarioError(
                        f"{where}: euler_deg {label} {v:g} is out of range; must be in "
                        f"[{-lim:g}, {lim:g}] deg (ZYX Euler angles; give q = [w, x, y, z] "
                        f"for any attitude)"
                    )
            q = qm.from_euler(math.radians(r), math.radians(p), math.radians(y))
        elif "q" in ev:
            try:
                q = qm.validate_unit(_vector(ev["q"], 4, f"{where} q"))
            except ValueError as exc:
                raise ScenarioError(f"{where} q: {exc}") from None
        thrust = None
        if "thrust" in ev:
            thrust = _number(ev["thrust"], f"{where} thrust")
            if not 0.0 <= thrust <= 1.0:
                raise ScenarioError(f"{where}: thrust must be in [0, 1], got {thrust}")
        arm = ev.get("arm", False)
        disarm = ev.get("disarm", False)
        if not isinstance(arm, bool) or not isinstance(disarm, bool):
            raise ScenarioError(f"{where}: arm/disarm must be true or false")
        if arm and disarm:
            raise ScenarioError(f"{where}: cannot arm and disarm at once")
        if q is None and thrust is None and not arm and not disarm:
            raise ScenarioError(f"{where}: does nothing (no target, thrust, arm or disarm)")
        if events and t < events[-1].t:
            raise ScenarioError(
                f"{where}: t = {t:g} s comes before event {i} (t = {events[-1].t:g} s); "
                f"events must be in time order"
            )
        events.append(ScenarioEvent(t=t, q=q, thrust=thrust, arm=arm, disarm=disarm))
    settle = _number(data.get("settle_s", 2.0), f"{source}: settle_s")
    if settle < 0:
        raise ScenarioError(f"{source}: settle_s must be >= 0, got {settle}")
    duration = events[-1].t + settle
    if "duration_s" in data:
        duration = _number(data["duration_s"], f"{source}: duration_s")
        if duration < events[-1].t:
            raise ScenarioError(f"{source}: duration_s ends before the last event")
    default_thrust = None
    if "thrust" in data:
        default_thrust = _number(data["thrust"], f"{source}: thrust")
        if not 0.0 <= default_thrust <= 1.0:
            raise ScenarioError(f"{source}: thrust must be in [0, 1], got {default_thrust}")
    name = data.get("name", Path(source).stem)
    description = data.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        raise ScenarioError(f"{source}: name and description must be strings")
    return Scenario(
        name=name,
        events=tuple(events),
        duration_s=duration,
        description=description,
        thrust=default_thrust,
    )


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario TOML file.

    Raises:
        ScenarioError: missing or unreadable file, bad TOML, or an invalid event.
    """
    data = read_toml(path, ScenarioError, "scenario file")
    return parse_scenario(data, str(Path(path)))


class ScenarioPlayer:
    """Releases scenario events as simulation time passes (pure: time is given)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._next = 0
        self.t0: float | None = None

    def due(self, t_sim: float) -> list[ScenarioEvent]:
        """Events whose time has come by ``t_sim`` (s); the first call starts the clock."""
        if self.t0 is None:
            self.t0 = t_sim
        elapsed = t_sim - self.t0
        out = []
        events = self.scenario.events
        while self._next < len(events) and events[self._next].t <= elapsed + 1e-9:
            out.append(events[self._next])
            self._next += 1
        return out

    def finished(self, t_sim: float) -> bool:
        return self.t0 is not None and t_sim - self.t0 >= self.scenario.duration_s - 1e-9
