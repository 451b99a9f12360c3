"""Two instances side by side, numbered as PX4 SITL numbers them (``-i N``: system ID 1+N,
simulator port 4560+N, offboard API on 14540+N from 14580+N), each started by the real
launcher (``--gcs``), each with a MAVSDK client (mavsdk 4.x) of its own; each its own log.

The instance numbers are picked where every port they need is free right now, so the test
does not collide with a real SITL (instance 0) or another test on the machine.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.sitl_pair import wait_for
from tools.procs import ROOT

try:
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.telemetry import Telemetry
except Exception as exc:  # ImportError, or the native library failing to load
    pytest.skip(f"MAVSDK (mavsdk 4.x) cannot be loaded: {exc}", allow_module_level=True)


def ports(n: int) -> list[int]:
    return [4560 + n, 18570 + n, 14540 + n, 14580 + n]


def free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def two_free_instances() -> tuple[int, int]:
    for n in range(11, 90, 2):
        if all(free(p) for p in ports(n) + ports(n + 1)):
            return n, n + 1
    pytest.skip("no two instance numbers with free ports")


def test_two_instances_each_with_a_mavsdk_client(tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    insts = two_free_instances()
    sdks = []
    launchers: list[subprocess.Popen[bytes]] = []
    try:
        for n in insts:
            sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            sdk.add_any_connection(f"udpin://127.0.0.1:{14540 + n}")
            sdks.append(sdk)
            log = open(tmp_path / f"launch{n}.log", "wb")  # noqa: SIM115 - the child keeps it
            launchers.append(subprocess.Popen(
                [sys.executable, str(ROOT / "tools" / "sitl_launch.py"), "--gcs", "-i", str(n),
                 "--log-dir", str(tmp_path / "logs"), "--can", "none", "--duration", "90"],
                stdout=log, stderr=subprocess.STDOUT, env=env, cwd=str(ROOT),
                start_new_session=True,
            ))

        def logs() -> str:
            return "\n".join((tmp_path / f"launch{n}.log").read_text(errors="replace")[-1500:]
                             for n in insts)

        for n, sdk in zip(insts, sdks, strict=True):
            system = sdk.first_autopilot(20.0)
            assert system is not None, f"MAVSDK on {14540 + n} found no autopilot\n" + logs()
            assert system.get_system_id() == 1 + n  # PX4's numbering
            telemetry = Telemetry(system)
            # the simulator and the flight controller have linked: attitude to arm on
            assert wait_for(lambda n=n: "linked;" in (tmp_path / f"launch{n}.log").read_text(),
                            20.0), logs()
            Action(system).arm()
            assert wait_for(telemetry.armed, 5.0), logs()
        # each its own log, named for its instance
        names = sorted(p.name for p in (tmp_path / "logs").glob("*.tlog"))
        assert len(names) == 2 and all(f"_fc_i{n}" in " ".join(names) for n in insts), names
    finally:
        for sdk in sdks:
            sdk.destroy()
        for p in launchers:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        for p in launchers:
            try:
                p.wait(20.0)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
