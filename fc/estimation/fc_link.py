"""The estimator path's wire side in the flight controller (fc/process.py calls it).

On ``--attitude-source estimator`` the simulator sends, per control period, one HIL_SENSOR per
IMU sample and then SYSTEM_TIME (``time_boot_ms`` = the period's time): the tick the flight
controller answers with HIL_ACTUATOR_CONTROLS, as it answers ATTITUDE_QUATERNION on the truth
path (docs/PROTOCOL.md). `SensorPath.on_datagram` decodes both (a period's bundle in one pass,
HIL_SENSOR and the tick unpacked inline with FastUnpacker's checks; a packet alone through
FastUnpacker) and feeds fc/estimation/sensor_input.py; at a tick it leaves the attitude and rates
to steer on in `answer`, and applies the sensor failsafe to the core: while the estimate is
invalid the vehicle is disarmed (motors off, as for a dead link) and arming is refused.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fc.control.px4.chain import Px4Chain
from fc.estimation.params import EstimatorParams
from fc.estimation.sensor_input import SensorInput
from protocol.mavlink import FastUnpacker, crc16, mavlink

SIM_COMPONENT_ID = 51
#: what a bundle may hold (all ids < 256): samples, the tick, the ground truth (logged only)
_IDS = (mavlink.MAVLINK_MSG_ID_HIL_SENSOR, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
        mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION)
_TRUTH_ID = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
_HIL_ID = mavlink.MAVLINK_MSG_ID_HIL_SENSOR
_TICK_ID = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
_ZEROS = bytes(256)


class SensorPath:
    """HIL_SENSOR and SYSTEM_TIME from the simulator -> `SensorInput` -> the core's inputs.

    Args:
        codec: the flight controller's simulator-side codec (counts the packets).
        core: the FlightCore (its ``attitude_fault``, ``disarm`` and events are used).
        params: estimator tuning (when no ``store``).
        store: the parameter store (fc/params/store.py): its ``estimator`` table is followed,
            so a PARAM_SET of an EKF2_* parameter takes effect at the next tick.
    """

    def __init__(self, codec: Any, core: Any, params: EstimatorParams | None = None,
                 store: Any = None) -> None:
        self.store = store
        if store is not None:
            params = store.estimator
        self.input = SensorInput(params)
        self.core = core
        self._hil = FastUnpacker(codec, mavlink.MAVLink_hil_sensor_message)
        self._codec = codec
        hil = mavlink.MAVLink_hil_sensor_message
        self._hil_size: int = hil.unpacker.size
        self._hil_extra = bytes([hil.crc_extra])
        self._hil_unpack = hil.unpacker.unpack
        tick = mavlink.MAVLink_system_time_message
        self._tick_size: int = tick.unpacker.size
        self._tick_extra = bytes([tick.crc_extra])
        self._tick_unpack = tick.unpacker.unpack
        self._tick = FastUnpacker(codec, mavlink.MAVLink_system_time_message)
        self.answer: tuple[int, tuple[float, float, float, float], tuple[float, float, float]] \
            = (0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self._q_last: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self.foreign_ids = 0  # HIL_SENSOR of another sensor id (only id 0 is used)
        self.bad_packets = 0  # packets in a bundle that failed their checks (CRC, length)
        self._rate_lag = 0.0  # the control-gyro filters' lag the core was told, s

    def on_datagram(self, data: bytes, log: Callable[[bytes], None]) -> bool | None:
        """One datagram from the simulator: the period's HIL_SENSOR packets and its SYSTEM_TIME
        tick, concatenated (or any of them alone). Each packet goes to ``log`` (the tlog keeps
        one record per packet). None: not a sensor-path datagram (nothing consumed). False:
        samples only. True: a tick came; the control step's inputs are in `answer`
        ``(t_ms, q, rates)``."""
        n = len(data)
        if n < 12 or data[0] != 253:
            return None
        first = 12 + data[1] + (13 if data[2] & 1 else 0)
        if first == n:
            return self._packet(data, log)
        ends = []
        i = 0
        while i < n:
            # a MAVLink 2 packet of one of the bundle's ids (all < 256), else the generic
            # decoder takes the whole datagram
            if (n - i < 12 or data[i] != 253 or data[i + 7] not in _IDS or data[i + 8]
                    or data[i + 9]):
                return None
            i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            ends.append(i)
        if i != n:
            return None
        # the packets in order; HIL_SENSOR unpacked here (FastUnpacker's checks inlined: an
        # unsigned packet of its own length, CRC, the codec not signing), the rest by _packet
        ticked = False
        i = 0
        hil_size = self._hil_size
        hil_extra = self._hil_extra
        hil_unpack = self._hil_unpack
        tick_size, tick_extra, tick_unpack = self._tick_size, self._tick_extra, self._tick_unpack
        codec = self._codec
        for j in ends:
            p = data[i:j]
            mid = p[7]
            if mid == _TRUTH_ID:
                log(p)  # ground truth: for the log only, the estimator never sees it
            elif (mid == _HIL_ID and not p[2] and 0 < (plen := p[1]) <= hil_size
                  and j - i == 12 + plen and codec.mav.signing.secret_key is None
                  and crc16(p[1:10 + plen] + hil_extra) == p[10 + plen] | (p[11 + plen] << 8)):
                codec.stats.packets_ok += 1
                log(p)
                if p[6] == SIM_COMPONENT_ID:
                    f = hil_unpack(p[10:10 + plen] + _ZEROS[:hil_size - plen])
                    if f[15] != 0:
                        self.foreign_ids += 1
                    else:
                        self.input.on_hil_sensor(f[0], (f[1], f[2], f[3]), (f[4], f[5], f[6]),
                                                 (f[7], f[8], f[9]), f[14])
                        if self.input.stats.events:
                            self._events()
            elif (mid == _TICK_ID and not p[2] and p[6] == SIM_COMPONENT_ID
                  and 0 < (plen := p[1]) <= tick_size and j - i == 12 + plen
                  and codec.mav.signing.secret_key is None
                  and crc16(p[1:10 + plen] + tick_extra) == p[10 + plen] | (p[11 + plen] << 8)):
                codec.stats.packets_ok += 1
                log(p)
                self._on_tick(int(tick_unpack(p[10:10 + plen] + _ZEROS[:tick_size - plen])[1]))
                ticked = True
            else:
                r = self._packet(p, log)
                if r is None:
                    log(p)  # a bad packet inside a bundle: logged, not used
                    self.bad_packets += 1
                elif r:
                    ticked = True
            i = j
        return ticked

    def _packet(self, data: bytes, log: Callable[[bytes], None]) -> bool | None:
        got = self._hil.unpack(data)
        if got is not None:
            log(data)
            if got[1] == SIM_COMPONENT_ID:
                f = got[2]
                if f[15] != 0:
                    self.foreign_ids += 1
                else:
                    self.input.on_hil_sensor(f[0], (f[1], f[2], f[3]), (f[4], f[5], f[6]),
                                             (f[7], f[8], f[9]), f[14])
                    self._events()
            return False
        got = self._tick.unpack(data)
        if got is None or got[1] != SIM_COMPONENT_ID:
            return None
        log(data)
        self._on_tick(int(got[2][1]))
        return True

    def _on_tick(self, t_ms: int) -> None:
        """The period's tick (SYSTEM_TIME ``time_boot_ms``): the estimate to steer on into
        `answer`, the sensor failsafe applied to the core."""
        store = self.store
        if store is not None and store.estimator is not self.input.params:
            self.input.set_params(store.estimator)  # a PARAM_SET (the tables are frozen)
        est = self.input.tick(t_ms * 1000)
        core = self.core
        fault = self.input.fault
        if est is None:
            core.attitude_fault = f"no attitude ({fault})"
            if core.armed:
                core.disarm(f"Failsafe: {fault}: disarmed")
            self.answer = (t_ms, self._q_last, (0.0, 0.0, 0.0))
        else:
            core.attitude_fault = None
            self._q_last = est[0]
            # PX4's chain filters the rates itself (its GyroPipeline at IMU_GYRO_CUTOFF, as
            # on the truth path): it gets them unfiltered, or it would filter them twice
            rates = self.input.rates_raw if isinstance(core.controller, Px4Chain) else est[1]
            self.answer = (t_ms, est[0], rates)
            lag = getattr(self.input.control_gyro_filter, "delay_s", 0.0)
            if lag != self._rate_lag:  # the filters are designed on the first sample
                self._rate_lag = lag
                core.set_rate_lag(lag)
        self._events()

    def _events(self) -> None:
        if self.input.stats.events:
            for severity, text in self.input.take_events():
                self.core._say(severity, text)
