"""Real MAVProxy (headless, scripted through stdin) against the real processes.

MAVProxy listens on a free port the flight controller sends to; commands go to its stdin
(kept open while it works: it exits at end of input). It fetches the parameter list (with
``param_ftp`` off, so over PARAM_REQUEST_LIST), sets parameters (the flight controller accepts
them and persists them; refuses one out of range), and arms. Skipped, with the reason, where
MAVProxy is not installed or cannot start.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from fc.params.store import ParamStore, read_parm
from tests.sitl_pair import ROOT, SitlPair, free_udp_port, wait_for

MODULES = "link,signing,param,cmdlong,mode,arm"


def mavproxy_script() -> Path | None:
    beside = Path(sys.executable).parent / "mavproxy.py"
    if beside.exists():
        return beside
    found = shutil.which("mavproxy.py")
    return Path(found) if found else None


class MavProxy:
    """One headless MAVProxy process; its output is collected line by line."""

    def __init__(self, script: Path, port: int, cwd: Path) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(
            [sys.executable, str(script), f"--master=udpin:127.0.0.1:{port}", "--no-state",
             f"--default-modules={MODULES}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            cwd=str(cwd), env=env, start_new_session=True,
        )
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            with self._lock:
                self.lines.append(raw.decode("utf-8", errors="replace").rstrip())

    def output(self) -> str:
        with self._lock:
            return "\n".join(self.lines)

    def seen(self, text: str, after: int = 0) -> bool:
        with self._lock:
            return any(text in line for line in self.lines[after:])

    def mark(self) -> int:
        with self._lock:
            return len(self.lines)

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write((command + "\n").encode())
        self.proc.stdin.flush()

    def close(self) -> None:
        """End of input makes it exit; kill its process group if it does not."""
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
        self._reader.join(5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


@pytest.fixture
def mavproxy_path() -> Path:
    if importlib.util.find_spec("MAVProxy") is None:
        pytest.skip("MAVProxy is not installed (pip install MAVProxy)")
    script = mavproxy_script()
    if script is None:
        pytest.skip("mavproxy.py not found beside the interpreter or on PATH")
    return script


def parm_value(path: Path, name: str) -> float | None:
    try:
        values, _ = read_parm(path)
    except Exception:
        return None
    return values.get(name)


def connect_and_fetch(mp: MavProxy, pair: SitlPair) -> None:
    """Wait for MAVProxy, start the pair, wait until MAVProxy sees the vehicle, then fetch the
    whole parameter list over PARAM_REQUEST_LIST (skips the test if MAVProxy cannot start)."""
    started = wait_for(lambda: mp.seen("Connect") or mp.proc.poll() is not None, 20.0)
    if not started or mp.proc.poll() is not None:
        pytest.skip(f"MAVProxy cannot start: {mp.output()[-800:]}")
    mp.send("set param_ftp false")
    pair.start()
    assert wait_for(lambda: mp.seen("online system 1"), 10.0), mp.output() + pair.logs()
    at = mp.mark()
    mp.send("param fetch")
    n_params = len(ParamStore(None))
    assert wait_for(lambda: mp.seen(f"Received {n_params} parameters", at), 10.0), mp.output()


def test_mavproxy_lists_and_sets_parameters_and_arms(tmp_path: Path, mavproxy_path: Path) -> None:
    pair = SitlPair(tmp_path)
    pair.gcs_port = free_udp_port()
    parm = tmp_path / "fc.parm"
    mp = MavProxy(mavproxy_path, pair.gcs_port, tmp_path)
    try:
        connect_and_fetch(mp, pair)  # the parameter list, over PARAM_REQUEST_LIST
        at = mp.mark()
        mp.send("param show COM_OF_LOSS_T")
        assert wait_for(lambda: mp.seen("COM_OF_LOSS_T", at), 5.0)

        # a float parameter: accepted, persisted, and MAVProxy's copy updated from PARAM_VALUE
        mp.send("param set COM_OF_LOSS_T 0.8")
        assert wait_for(lambda: parm_value(parm, "COM_OF_LOSS_T") == 0.8, 10.0), mp.output()

        def shows(value: float) -> bool:
            at = mp.mark()
            mp.send("param show COM_OF_LOSS_T")
            time.sleep(0.2)
            for line in mp.output().splitlines()[at:]:
                words = line.split()
                if "COM_OF_LOSS_T" in words[:-1]:
                    try:
                        if abs(float(words[-1]) - value) < 1e-6:  # MAVProxy shows the float32
                            return True
                    except ValueError:
                        pass
            return False

        assert wait_for(lambda: shows(0.8), 5.0, step=0.1), mp.output()

        # out of range: refused (STATUSTEXT), the old value kept
        at = mp.mark()
        mp.send("param set COM_OF_LOSS_T 99")
        assert wait_for(lambda: mp.seen("Refused", at), 5.0), mp.output()
        assert parm_value(parm, "COM_OF_LOSS_T") == 0.8

        # an integer parameter: MAVProxy sends it bytewise as the INT32 type we announced
        mp.send("param set MIX_SAT_MODE 1")
        assert wait_for(lambda: parm_value(parm, "MIX_SAT_MODE") == 1.0, 10.0), mp.output()

        # arm
        at = mp.mark()
        mp.send("arm throttle")
        assert wait_for(lambda: mp.seen("ARMED", at), 10.0), mp.output() + pair.logs()
        assert mp.seen("COMPONENT_ARM_DISARM: ACCEPTED", at)
        at = mp.mark()
        mp.send("disarm")
        assert wait_for(lambda: mp.seen("DISARMED", at), 10.0), mp.output()
    finally:
        mp.close()
        pair.stop()
    assert "Armed" in (tmp_path / "fc.log").read_text()
    assert pair.fc is not None and pair.fc.returncode == 0, pair.logs()


def test_mavproxy_on_a_px4_heartbeat_shows_integers_and_px4_mode_names(
    tmp_path: Path, mavproxy_path: Path
) -> None:
    """``fc --autopilot px4``: MAVProxy decodes integer parameters bytewise (it does so only for
    a PX4 heartbeat; with the default GENERIC it shows the int32 bits as a tiny float) and
    names the PX4 modes."""
    pair = SitlPair(tmp_path, fc_args=["--autopilot", "px4"])
    pair.gcs_port = free_udp_port()
    parm = tmp_path / "fc.parm"
    mp = MavProxy(mavproxy_path, pair.gcs_port, tmp_path)
    try:
        connect_and_fetch(mp, pair)
        mp.send("param set MIX_SAT_MODE 2")
        assert wait_for(lambda: parm_value(parm, "MIX_SAT_MODE") == 2.0, 10.0), mp.output()

        def shows_integer(name: str, value: int) -> bool:
            at = mp.mark()
            mp.send(f"param show {name}")
            time.sleep(0.2)
            for line in mp.output().splitlines()[at:]:
                words = line.split()
                if name in words[:-1] and words[-1] == str(value):
                    return True
            return False

        assert wait_for(lambda: shows_integer("MIX_SAT_MODE", 2), 5.0, step=0.1), mp.output()

        # PX4 mode names: MAVProxy names the mode (its prompt), also after a change.
        # (Its `mode LOITER` fails in MAVProxy itself for a PX4 vehicle: it hands pymavlink's
        # px4_map tuple to set_mode; the command below is what it would send.)
        assert wait_for(lambda: mp.seen("STABILIZED>"), 5.0), mp.output()
        mp.send("arm throttle")
        assert wait_for(lambda: "Armed" in (tmp_path / "fc.log").read_text(), 10.0), (
            mp.output() + pair.logs())
        at = mp.mark()
        mp.send("long DO_SET_MODE 29 4 3")  # AUTO / LOITER: the flight controller's HOLD
        assert wait_for(lambda: "Mode: HOLD" in (tmp_path / "fc.log").read_text(), 10.0), (
            mp.output() + pair.logs())
        assert wait_for(lambda: mp.seen("LOITER>", at), 5.0), mp.output()
    finally:
        mp.close()
        pair.stop()
    assert pair.fc is not None and pair.fc.returncode == 0, pair.logs()
