"""A simple battery for the simulated vehicle (the vehicle file's ``[battery]`` table).

Pure: no clock, no socket. The current follows the rotors' thrust as momentum theory has the
power follow it (``P ~ T^1.5``): ``I = idle + hover * (T / T_hover)^1.5``, with the hover
current a property of the real vehicle (the file says it). The charge drawn lowers the state of
charge; the open-circuit voltage is linear in it per cell between ``v_cell_empty`` and
``v_cell_full``, and the terminal voltage sags by ``I * R``. Below 0 % the pack stays at
empty (nothing cuts the motors: the ground station sees it). Units: A, V, s, mAh.

TOML (all fields required when the table is present)::

    [battery]
    cells = 3                 # in series
    capacity_mah = 5100
    v_cell_full = 4.2         # V per cell at 100 %
    v_cell_empty = 3.5        # V per cell at 0 %
    resistance_ohm = 0.02     # the pack's internal resistance
    hover_current_a = 14.0    # at hover thrust
    idle_current_a = 0.5      # avionics, rotors still
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


class BatteryError(ValueError):
    """An invalid ``[battery]`` table (the message names the field)."""


@dataclass(frozen=True)
class Battery:
    cells: int
    capacity_mah: float
    v_cell_full: float
    v_cell_empty: float
    resistance_ohm: float
    hover_current_a: float
    idle_current_a: float

    def __post_init__(self) -> None:
        if not (isinstance(self.cells, int) and 1 <= self.cells <= 14):
            raise BatteryError(f"field 'battery.cells' must be an integer 1..14, got "
                               f"{self.cells!r}")
        for name in ("capacity_mah", "v_cell_full", "v_cell_empty", "hover_current_a"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise BatteryError(f"field 'battery.{name}' must be > 0, got {v!r}")
        for name in ("resistance_ohm", "idle_current_a"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise BatteryError(f"field 'battery.{name}' must be >= 0, got {v!r}")
        if self.v_cell_empty >= self.v_cell_full:
            raise BatteryError("field 'battery.v_cell_empty' must be below v_cell_full")


def battery_from_dict(data: Any) -> Battery:
    """A `Battery` from the parsed ``[battery]`` table. Raises BatteryError."""
    if not isinstance(data, dict):
        raise BatteryError("field 'battery' must be a table")
    fields = ("cells", "capacity_mah", "v_cell_full", "v_cell_empty", "resistance_ohm",
              "hover_current_a", "idle_current_a")
    unknown = set(data) - set(fields)
    if unknown:
        raise BatteryError(f"field 'battery.{sorted(unknown)[0]}': unknown field (allowed: "
                           f"{', '.join(fields)})")
    values: dict[str, Any] = {}
    for f in fields:
        if f not in data:
            raise BatteryError(f"field 'battery.{f}' missing")
        v = data[f]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise BatteryError(f"field 'battery.{f}' must be a number, got {v!r}")
        values[f] = v if f == "cells" else float(v)
    return Battery(**values)


@dataclass(frozen=True)
class BatteryReading:
    """What BATTERY_STATUS reports."""

    voltage_v: float  # terminal voltage of the pack
    current_a: float
    consumed_mah: float
    energy_j: float
    remaining: float  # state of charge, 0..1


class BatteryModel:
    """The charge drawn from `Battery` over time (starts full).

    Args:
        battery: the pack.
        hover_thrust_n: the total thrust that hovers the vehicle (m g), N.
    """

    def __init__(self, battery: Battery, hover_thrust_n: float) -> None:
        self.battery = battery
        self._inv_hover = 1.0 / hover_thrust_n
        self.consumed_as = 0.0  # A*s
        self.energy_j = 0.0
        self.current_a = battery.idle_current_a

    def step(self, thrust_n: float, dt: float) -> None:
        """Draw the current of ``thrust_n`` (total, N) for ``dt`` s."""
        b = self.battery
        x = max(0.0, thrust_n) * self._inv_hover
        self.current_a = b.idle_current_a + b.hover_current_a * x * math.sqrt(x)
        self.consumed_as += self.current_a * dt
        self.energy_j += self.voltage() * self.current_a * dt

    def remaining(self) -> float:
        cap_as = self.battery.capacity_mah * 3.6
        return max(0.0, 1.0 - self.consumed_as / cap_as)

    def voltage(self) -> float:
        b = self.battery
        ocv = b.v_cell_empty + (b.v_cell_full - b.v_cell_empty) * self.remaining()
        return max(0.0, b.cells * ocv - self.current_a * b.resistance_ohm)

    def reading(self) -> BatteryReading:
        return BatteryReading(self.voltage(), self.current_a, self.consumed_as / 3.6,
                              self.energy_j, self.remaining())


UINT16_MAX = 65535
INT16_MAX = 32767


def battery_status(r: BatteryReading, cells: int) -> Any:
    """BATTERY_STATUS (MAVLink common) for reading ``r``: the pack's voltage spread evenly over
    its cells (mV; unused cells UINT16_MAX), current cA, consumed mAh, energy hJ, remaining %,
    no temperature (INT16_MAX), no time estimate (0)."""
    from pymavlink.dialects.v20 import common as mavlink

    n = max(1, min(10, cells))
    cell_mv = min(UINT16_MAX - 1, int(round(1000.0 * r.voltage_v / n)))
    volts = [cell_mv] * n + [UINT16_MAX] * (10 - n)
    pct = int(round(100.0 * r.remaining))
    state = (mavlink.MAV_BATTERY_CHARGE_STATE_OK if pct > 15
             else mavlink.MAV_BATTERY_CHARGE_STATE_LOW if pct > 5
             else mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL)
    return mavlink.MAVLink_battery_status_message(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, INT16_MAX, volts,
        int(round(100.0 * r.current_a)), int(round(r.consumed_mah)),
        int(round(r.energy_j / 100.0)), pct, 0, state, [0, 0, 0, 0], 0, 0,
    )
