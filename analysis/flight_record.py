"""The flight's record at the head of a flight controller's tlog: which vehicle flew (name,
SHA-256 of its file, where it was read) and every parameter (PARAM_VALUE), as fc/start.py
writes them (log only, from component 155, MAV_COMP_ID_LOG); and the scenario steps the
flight controller (component 1) said it did not fly.

`vehicle_for(record)` finds the vehicle file again (where it was read, else by name in
``sitl/vehicles``) and refuses one whose content is no longer what flew, so the analysis
judges a log against the bound of the vehicle that flew it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common

from fc.airframe import VEHICLES_DIR, VehicleRecord, file_sha256, parse_record_text
from fc.link.gcs import float32_decimal
from fc.start import RECORD_COMPONENT_ID
from protocol.tlog import read_tlog


class RecordError(ValueError):
    """The recorded vehicle cannot be found as it flew (the message says what to pass)."""


@dataclass
class FlightRecord:
    vehicle: VehicleRecord | None = None
    params: dict[str, float] = field(default_factory=dict)
    #: STATUSTEXTs of the flight controller that say a scenario step was not flown
    not_flown: list[str] = field(default_factory=list)


def read_flight_record(path: str | Path) -> FlightRecord:
    """The record in ``path`` (the flight controller's, component 1) and its "not flown"
    texts. A log without a record (another vehicle's, an older one) gives an empty record.

    Raises:
        TlogError: the file is missing, empty or holds no valid MAVLink.
    """
    data = read_tlog(path, {"STATUSTEXT", "PARAM_VALUE"})
    rec = FlightRecord()
    pv = data.get("PARAM_VALUE")
    if pv is not None:
        real32 = int(common.MAV_PARAM_TYPE_REAL32)
        for name, value, ptype, comp in zip(pv["param_id"], pv["param_value"], pv["param_type"],
                                            pv.compid, strict=True):
            if comp != RECORD_COMPONENT_ID or str(name) in rec.params:
                continue
            v = float(value)
            if int(ptype) != real32:  # integers travel bytewise
                v = float(struct.unpack("<i", struct.pack("<f", v))[0])
            rec.params[str(name)] = float32_decimal(v)
    st = data.get("STATUSTEXT")
    if st is not None:
        chunks: dict[int, dict[int, list[str]]] = {}  # per component, per text id
        for text, ident, seq, comp in zip(st["text"], st["id"], st["chunk_seq"], st.compid,
                                          strict=True):
            if comp not in (1, RECORD_COMPONENT_ID):
                continue
            whole = _reassemble(str(text), int(ident), int(seq), chunks.setdefault(comp, {}))
            if whole is None:
                continue
            if comp == RECORD_COMPONENT_ID:
                if rec.vehicle is None and (got := parse_record_text(whole)) is not None:
                    rec.vehicle = got
            elif "not flown" in whole:
                rec.not_flown.append(whole)
    return rec


def _reassemble(text: str, ident: int, seq: int, chunks: dict[int, list[str]]) -> str | None:
    """A whole text from STATUSTEXT chunks (MAVLink 2: same ``id``, ``chunk_seq`` 0, 1, ..;
    a chunk shorter than 50 characters ends it); None while a text is incomplete."""
    if ident == 0:
        return text
    parts = chunks.setdefault(ident, [])
    if seq == 0:
        parts.clear()
    parts.append(text)
    if len(text) < 50:
        chunks.pop(ident, None)
        return "".join(parts)
    return None


def vehicle_for(record: VehicleRecord) -> Path:
    """The vehicle file that flew: where it was read, else ``sitl/vehicles/NAME.toml``, if its
    SHA-256 is still the one recorded.

    Raises:
        RecordError: no such file, or its content changed since the flight.
    """
    candidates = [Path(record.path), VEHICLES_DIR / f"{record.name}.toml"]
    seen: list[str] = []
    for c in candidates:
        try:
            sha = file_sha256(c)
        except OSError:
            seen.append(f"{c}: not found")
            continue
        if sha == record.sha256:
            return c
        seen.append(f"{c}: sha256 {sha[:12]}..")
    raise RecordError(
        f"the log's vehicle {record.name} (sha256 {record.sha256[:12]}.., read from "
        f"{record.path}) is not found as it flew ({'; '.join(seen)}): pass --vehicle FILE"
    )
