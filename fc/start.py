"""What the flight controller does once at start: the parameters in their order of precedence,
the flight's record at the head of the tlog, and a start in the air.

Order of precedence (later wins): the defaults, the parameter file (``--params``), the vehicle
file's airframe estimates (``--vehicle``, fc/airframe.py: the vehicle that flies is the single
source of truth for them), then the parameters given on purpose (``--param``).
"""

from __future__ import annotations

import logging
from typing import Any

from fc.airframe import VehicleRecord
from fc.core import AUTO_LOITER, MAV_SEVERITY_INFO, FlightCore, MainMode
from fc.params.store import ParamStore
from fc.params.table import ParamError

log = logging.getLogger(__name__)

#: the flight's record is written to the tlog only, as from MAV_COMP_ID_LOG (155): it never
#: went over a link, and tools that account for what component 1 sent do not count it
RECORD_COMPONENT_ID = 155


def apply_start_values(
    store: ParamStore, vehicle: VehicleRecord | None, overrides: dict[str, float]
) -> list[str]:
    """Apply the vehicle's airframe estimates, then ``overrides``, to ``store`` (already loaded
    from its file). Returns the problems (one message per refused value; the rest applied).

    A parameter file value the vehicle replaces is logged (a file saved while another vehicle
    flew would otherwise fly this one on that one's estimates)."""
    problems: list[str] = []
    if vehicle is not None:
        for name, value in vehicle.values.items():
            old = store.value(name)
            try:
                store.set(name, value)
            except ParamError as exc:
                problems.append(f"vehicle {vehicle.path}: {exc}")
                continue
            if store.path is not None and abs(old - store.value(name)) > 1e-12 * max(1.0, abs(old)):
                log.info("%s: %s %g replaced by vehicle %s's %g", store.path, name, old,
                         vehicle.name, value)
    for name, value in overrides.items():
        try:
            store.set(name, value)
        except ParamError as exc:
            problems.append(f"--param {name}: {exc}")
    return problems


def record_messages(gcs: Any, vehicle: VehicleRecord | None) -> list[Any]:
    """The flight's record for the head of the tlog (written from `RECORD_COMPONENT_ID`):
    which vehicle (STATUSTEXT, split the MAVLink 2 way: `fc.airframe.parse_record_text` reads
    it back) and every parameter as PARAM_VALUE (as MAVProxy logs a parameter download:
    pymavlink's ``mavparms`` reads them)."""
    out: list[Any] = []
    if vehicle is not None:
        out += gcs.statustexts(MAV_SEVERITY_INFO, vehicle.text())
    for name in gcs.store.names:
        pv = gcs.param_value(name)
        if pv is not None:
            out.append(pv)
    return out


def start_in_the_air(core: FlightCore, t_wall: float) -> None:
    """A start in the air (the simulator's ``--altitude``): armed at once, in HOLD (level,
    heading and altitude held), so the vehicle does not fall before anyone can arm it."""
    ok, reason = core.arm(t_wall, force=True)
    if not ok:  # pragma: no cover - a forced arm fails only without a valid target
        log.error("start in the air: %s", reason)
        return
    core.set_mode(MainMode.AUTO, AUTO_LOITER)
    core.level_target()
    core._say(MAV_SEVERITY_INFO, "Started in the air: armed, Mode: HOLD")



def step_not_flown(core: FlightCore) -> str | None:
    """Why a scenario's attitude step would not be flown now (None: it will be): disarmed,
    sticks in command (STABILIZED/ALTCTL with MANUAL_CONTROL), or TAKEOFF/LAND (level)."""
    if not core.armed:
        return "disarmed"
    if core.main_mode in (MainMode.STABILIZED, MainMode.ALTCTL) and core.sticks is not None \
            and not core.sticks_lost:
        return f"the sticks fly {core.mode_name()}"
    if core.main_mode == MainMode.AUTO and core.sub_mode != AUTO_LOITER:
        return f"mode {core.mode_name()}"
    return None
