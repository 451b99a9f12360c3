"""What an offboard client sends PX4 to fly attitude setpoints, as pure message builders.

This is what MAVSDK's ``Offboard.set_attitude`` / ``start()`` and ``Action.arm()`` put on the
wire, written from PX4 v1.16.1's receiving side (``mavlink_receiver.cpp``
``handle_message_set_attitude_target``, ``Commander.cpp`` ``VEHICLE_CMD_DO_SET_MODE``,
``px4_custom_mode.h``); no I/O here (the driver is ``tools/px4_offboard.py``).

- SET_ATTITUDE_TARGET: the attitude ``q`` (w, x, y, z; body FRD -> world NED, the MAVLink
  convention and ours) and the collective ``thrust`` in PX4's normalized units (0..1; PX4's
  ``fill_thrust`` makes it ``thrust_body[2] = -thrust`` for a multicopter). The type mask
  ignores the roll and pitch rates (else PX4 also publishes a rate setpoint) and, unless a yaw
  rate is given, the yaw rate (PX4 then sets ``yaw_sp_move_rate`` NaN: no yaw feed-forward).
  PX4 publishes it only while in OFFBOARD, and enters OFFBOARD only while such a stream is
  fresh (``offboard_control_mode``, ``COM_OF_LOSS_T``): stream before and during.
- MAV_CMD_DO_SET_MODE: param1 ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, param2 PX4's custom main
  mode (OFFBOARD = 6), param3 the sub mode (0).
- MAV_CMD_COMPONENT_ARM_DISARM: param1 1 arm / 0 disarm; param2 21196 forces (not used to arm).
- MAV_CMD_SET_MESSAGE_INTERVAL: param1 message id, param2 interval in us (PX4's stream rates
  follow its own clock, which in lockstep is the simulator's).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

# px4_custom_mode.h, enum PX4_CUSTOM_MAIN_MODE (v1.16.1)
PX4_CUSTOM_MAIN_MODE_MANUAL = 1
PX4_CUSTOM_MAIN_MODE_ALTCTL = 2
PX4_CUSTOM_MAIN_MODE_POSCTL = 3
PX4_CUSTOM_MAIN_MODE_AUTO = 4
PX4_CUSTOM_MAIN_MODE_ACRO = 5
PX4_CUSTOM_MAIN_MODE_OFFBOARD = 6
PX4_CUSTOM_MAIN_MODE_STABILIZED = 7

MAV_FORCE_ARM_MAGIC = 21196.0
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that skips the checks (PX4 and ArduPilot)."""

ATTITUDE_ONLY_MASK = (
    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)
"""Attitude and thrust only (bits 0, 1, 2): what MAVSDK's ``set_attitude`` sends."""


@dataclass(frozen=True)
class Px4Mode:
    """PX4's mode as its HEARTBEAT carries it in ``custom_mode``."""

    main: int
    sub: int

    @property
    def offboard(self) -> bool:
        return self.main == PX4_CUSTOM_MAIN_MODE_OFFBOARD


def px4_mode(custom_mode: int) -> Px4Mode:
    """Decode HEARTBEAT ``custom_mode`` (union px4_custom_mode: main mode in bits 16-23, sub
    mode in bits 24-31)."""
    return Px4Mode((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """The ``custom_mode`` word PX4 reports for ``main``/``sub`` (inverse of :func:`px4_mode`)."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


def attitude_target(
    time_boot_ms: int,
    q: Sequence[float],
    thrust: float,
    target_system: int,
    target_component: int = 0,
    yaw_rate: float | None = None,
) -> mavlink.MAVLink_set_attitude_target_message:
    """SET_ATTITUDE_TARGET for attitude ``q`` (w, x, y, z, normalised here) and PX4's
    normalized collective ``thrust`` (clipped to 0..1); ``yaw_rate`` rad/s is PX4's yaw
    feed-forward (None: ignored).

    Raises:
        ValueError: ``q`` is not four finite numbers of non-zero norm, or thrust is not finite.
    """
    if len(q) != 4:
        raise ValueError(f"an attitude quaternion has 4 components, got {len(q)}")
    n = math.sqrt(sum(c * c for c in q))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"attitude quaternion {tuple(q)} has no direction")
    if not math.isfinite(thrust):
        raise ValueError(f"thrust must be finite, got {thrust}")
    mask = ATTITUDE_ONLY_MASK
    rate = 0.0
    if yaw_rate is not None:
        if not math.isfinite(yaw_rate):
            raise ValueError(f"yaw rate must be finite, got {yaw_rate}")
        mask &= ~mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
        rate = float(yaw_rate)
    return mavlink.MAVLink_set_attitude_target_message(
        time_boot_ms & 0xFFFFFFFF,
        target_system,
        target_component,
        mask,
        [float(c) / n for c in q],
        0.0,
        0.0,
        rate,
        min(max(float(thrust), 0.0), 1.0),
    )


def command_long(
    target_system: int, target_component: int, command: int, *params: float
) -> mavlink.MAVLink_command_long_message:
    """COMMAND_LONG with up to seven params (the rest 0), confirmation 0."""
    if len(params) > 7:
        raise ValueError("COMMAND_LONG has seven params")
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target_system, target_component, command, 0, *p)


def set_mode(
    target_system: int, main: int, sub: int = 0, target_component: int = 1
) -> mavlink.MAVLink_command_long_message:
    """MAV_CMD_DO_SET_MODE to PX4 custom mode ``main``/``sub`` (OFFBOARD: main 6)."""
    return command_long(
        target_system,
        target_component,
        mavlink.MAV_CMD_DO_SET_MODE,
        float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
        float(main),
        float(sub),
    )


def arm_disarm(
    target_system: int, arm: bool, force: bool = False, target_component: int = 1
) -> mavlink.MAVLink_command_long_message:
    """MAV_CMD_COMPONENT_ARM_DISARM (``force``: param2 21196, skip the checks)."""
    return command_long(
        target_system,
        target_component,
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
        1.0 if arm else 0.0,
        MAV_FORCE_ARM_MAGIC if force else 0.0,
    )


def message_interval(
    target_system: int, message_id: int, rate_hz: float, target_component: int = 1
) -> mavlink.MAVLink_command_long_message:
    """MAV_CMD_SET_MESSAGE_INTERVAL: ``message_id`` at ``rate_hz`` (0: stop it)."""
    if not (math.isfinite(rate_hz) and rate_hz >= 0):
        raise ValueError(f"rate must be >= 0 Hz, got {rate_hz}")
    interval_us = -1.0 if rate_hz == 0 else 1e6 / rate_hz
    return command_long(
        target_system,
        target_component,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
        float(message_id),
        interval_us,
    )


def param_request_read(
    target_system: int, name: str, target_component: int = 1
) -> mavlink.MAVLink_param_request_read_message:
    """PARAM_REQUEST_READ of parameter ``name`` (by name: index -1).

    Raises:
        ValueError: the name is empty or longer than MAVLink's 16 characters.
    """
    if not 0 < len(name) <= 16:
        raise ValueError(f"a MAVLink parameter name has 1..16 characters, got {name!r}")
    return mavlink.MAVLink_param_request_read_message(
        target_system, target_component, name.encode("ascii"), -1)
