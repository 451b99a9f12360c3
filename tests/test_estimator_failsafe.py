"""The flight controller process on the estimator path when the IMU stream goes stale: a real
``python -m fc --attitude-source estimator`` over real UDP, this test playing the simulator
(sitl's own core and sensor encoder) and a ground station."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from protocol.mavlink import MavCodec, mavlink
from sitl.process import SimConfig, SimulatorCore, TelemetryEncoder
from sitl.sensors import SensorEncoder, SensorModel, SensorSpec
from sitl.vehicle import default_vehicle

ROOT = Path(__file__).resolve().parent.parent


def _port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return int(p)


class Gcs:
    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.addr = ("127.0.0.1", port)
        self.codec = MavCodec(255, 190)
        self.texts: list[str] = []
        self.acks: list[int] = []

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.sock.sendto(self.codec.encode(msg), self.addr)

    def arm(self) -> None:
        self.send(mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))

    def poll(self) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return
            for m in self.codec.decode(data):
                if m.get_type() == "STATUSTEXT":
                    self.texts.append(m.text)
                elif m.get_type() == "COMMAND_ACK" and \
                        m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                    self.acks.append(m.result)


def test_stale_imu_stream_disarms_and_blocks_arming_until_it_is_back(tmp_path: Path) -> None:
    sim_port, gcs_port = _port(), _port()
    fc = subprocess.Popen(
        [sys.executable, "-m", "fc", "--attitude-source", "estimator", "--lockstep",
         "--sim", f"udpout:127.0.0.1:{sim_port}", "--gcs", f"udpin:127.0.0.1:{gcs_port}",
         "--params", "none", "--no-tlog", "-q"],
        cwd=str(ROOT), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sim = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sim.bind(("127.0.0.1", sim_port))
    sim.settimeout(10.0)
    gcs = Gcs(gcs_port)
    try:
        _, fc_addr = sim.recvfrom(65535)  # the FC's heartbeat: it is there
        vehicle = default_vehicle()
        core = SimulatorCore(vehicle, SimConfig(lockstep=True, stand=True))
        core.attach_sensors(SensorModel(SensorSpec(), vehicle, 1000, np.random.default_rng(1)))
        codec = MavCodec(1, 51)
        enc, senc = TelemetryEncoder(codec), SensorEncoder(codec)
        rx = MavCodec(1, 51)
        armed_at: dict[str, float] = {}
        sim.settimeout(2.0)

        def period(with_samples: bool) -> bool:
            """Send one period (samples + tick), wait for the FC's answer; its armed flag."""
            bundle, _ = senc.encode(core, enc)
            if not with_samples:
                bundle = bundle[-1:]  # the tick alone: the IMU has gone silent
            sim.sendto(b"".join(bundle), fc_addr)
            t_us = core.time_us
            while True:
                data = sim.recv(65535)
                for m in rx.decode(data):
                    if m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == t_us:
                        core.on_actuator(m.time_usec, m.controls, m.mode)
                        core.advance_period()
                        return bool(m.mode & 128)

        for _ in range(250):  # 0.5 s
            period(True)
            gcs.poll()
        gcs.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        gcs.arm()
        for _ in range(100):
            if period(True):
                armed_at["first"] = core.time_s
                break
            time.sleep(0.002)
        assert "first" in armed_at, "the FC did not arm on a good IMU stream"
        stale_from = core.time_s
        armed = True
        while armed and core.time_s < stale_from + 1.0:
            armed = period(False)
        assert not armed
        assert core.time_s - stale_from == pytest.approx(0.1, abs=0.01)  # COM_IMU_LOSS_T
        gcs.arm()  # refused while the stream is stale
        for _ in range(50):
            period(False)
            time.sleep(0.002)
            gcs.poll()
        assert gcs.acks and gcs.acks[-1] != mavlink.MAV_RESULT_ACCEPTED
        for _ in range(50):  # the IMU is back
            period(True)
        gcs.arm()
        rearmed = False
        for _ in range(100):
            if period(True):
                rearmed = True
                break
            time.sleep(0.002)
        gcs.poll()
        assert rearmed
        joined = " | ".join(gcs.texts)
        assert "Sensor failure: IMU stale" in joined
        assert "Failsafe: IMU stale" in joined
        assert "Arming denied: no attitude (IMU stale" in joined
        assert "IMU back: EKF restarted" in joined
    finally:
        fc.terminate()
        try:
            fc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            fc.kill()
        sim.close()
        gcs.sock.close()
