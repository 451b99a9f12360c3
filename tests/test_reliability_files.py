"""Bad files give one clear message and a non-zero exit (no traceback); a parameter file is
never left half written, even when the flight controller is SIGKILLed while it saves.

Real processes: ``python -m sitl --vehicle/--scenario``, ``python -m fc --params/--scenario``
and ``tools/sitl_launch.py --scenario/--vehicle/--disturbance``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from fc.params.store import FC_PARAMS, ParamStore, read_parm  # noqa: E402
from tests.reliability_util import Gcs, free_ports, record  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
IRIS = (ROOT / "sitl" / "vehicles" / "iris.toml").read_text()
DEMO = (ROOT / "scenarios" / "default.toml").read_text()


def bad_files(tmp: Path, good: str) -> dict[str, Path]:
    """missing, empty, truncated (half the bytes), not TOML, binary, a directory, bad value."""
    files = {
        "missing": tmp / "missing.toml",
        "empty": tmp / "empty.toml",
        "truncated": tmp / "truncated.toml",
        "not TOML": tmp / "garbage.toml",
        "binary": tmp / "binary.toml",
        "directory": tmp,
    }
    files["empty"].write_text("")
    files["truncated"].write_text(good[: len(good) // 2].rsplit("\n", 1)[0] + "\n[[event\nt = ")
    files["not TOML"].write_text("this is { not toml\n")
    files["binary"].write_bytes(bytes(range(256)))
    return files


def run(argv: list[str], timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=timeout,
                          cwd=str(ROOT), env=env, stdin=subprocess.DEVNULL)


def assert_clear_failure(res: subprocess.CompletedProcess[str], name: str, what: str) -> str:
    err = res.stderr.strip()
    assert res.returncode != 0, f"{what} {name}: exit 0\n{err}"
    assert "Traceback" not in err, f"{what} {name}: traceback\n{err}"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"{what} {name}: expected one message, got\n{err}"
    return lines[0]


def test_bad_vehicle_and_disturbance_files_for_the_simulator(tmp_path: Path) -> None:
    files = bad_files(tmp_path, IRIS)
    invalid = tmp_path / "invalid.toml"
    invalid.write_text(IRIS.replace("mass", "mass = -1.0\nold_mass", 1))
    files["invalid value"] = invalid
    seen: dict[str, object] = {}
    for name, path in files.items():
        res = run(["-m", "sitl", "--vehicle", str(path), "--link", "udpin:127.0.0.1:0"])
        seen[f"sitl --vehicle {name}"] = assert_clear_failure(res, name, "sitl --vehicle")
    for name, path in bad_files(tmp_path, "[disturbance]\n").items():
        if name == "empty":
            continue  # an empty disturbance scenario is valid: no disturbance
        res = run(["-m", "sitl", "--scenario", str(path), "--link", "udpin:127.0.0.1:0"])
        seen[f"sitl --scenario {name}"] = assert_clear_failure(res, name, "sitl --scenario")
    record("files_sitl", seen)


def test_bad_scenario_and_parameter_files_for_the_fc(tmp_path: Path) -> None:
    seen: dict[str, object] = {}
    common = ["--sim", "udpout:127.0.0.1:9", "--gcs", "9:0", "--no-tlog"]
    for name, path in bad_files(tmp_path, DEMO).items():
        res = run(["-m", "fc", "--scenario", str(path), "--params", "none", *common])
        seen[f"fc --scenario {name}"] = assert_clear_failure(res, name, "fc --scenario")
    parm_cases: dict[str, str | bytes] = {
        "garbage line": "COM_OF_LOSS_T 0.7\nGARBAGE\n",
        "bad number": "COM_OF_LOSS_T zero\n",
        "out of range": "COM_OF_LOSS_T 1e6\n",
        "NaN": "COM_OF_LOSS_T nan\n",
        "unknown name": "NO_SUCH_PARAM 1\n",
        "truncated line": "COM_OF_LOSS_T\n",
        "binary": bytes(range(256)),
    }
    for name, content in parm_cases.items():
        p = tmp_path / f"{name.replace(' ', '_')}.parm"
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
        res = run(["-m", "fc", "--params", str(p), *common], timeout=15)
        seen[f"fc --params {name}"] = assert_clear_failure(res, name, "fc --params")
    res = run(["-m", "fc", "--params", str(tmp_path), *common], timeout=15)
    seen["fc --params directory"] = assert_clear_failure(res, "directory", "fc --params")
    record("files_fc", seen)


def test_bad_files_for_the_launcher(tmp_path: Path) -> None:
    seen: dict[str, object] = {}
    launcher = str(ROOT / "tools" / "sitl_launch.py")
    logs = ["--log-dir", str(tmp_path / "logs")]
    for name, path in bad_files(tmp_path, DEMO).items():
        res = run([launcher, "--scenario", str(path), *logs])
        seen[f"sitl_launch --scenario {name}"] = assert_clear_failure(res, name, "--scenario")
    for name, path in bad_files(tmp_path, IRIS).items():
        res = run([launcher, "--vehicle", str(path), *logs])
        seen[f"sitl_launch --vehicle {name}"] = assert_clear_failure(res, name, "--vehicle")
    record("files_launcher", seen)


def _start_fc(tmp: Path, parm: Path, gcs_port: int, local: int) -> subprocess.Popen[bytes]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    # no simulator: parameters are served without one
    return subprocess.Popen(
        [sys.executable, "-m", "fc", "--sim", "udpout:127.0.0.1:9", "--gcs",
         f"{gcs_port}:{local}", "--params", str(parm), "--no-tlog", "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
        env=env, cwd=str(ROOT), start_new_session=True)


@pytest.mark.slow
def test_parameter_file_survives_sigkill_during_a_param_set_storm(tmp_path: Path) -> None:
    """SIGKILL the FC at random moments while it saves after each of a storm of PARAM_SETs:
    the file is always complete and parseable (every parameter, every value in range), and
    equal to a state the FC reached; never half written."""
    parm = tmp_path / "fc.parm"
    rng = np.random.default_rng(8)
    spec = next(s for s in FC_PARAMS if s.name == "COM_OF_LOSS_T")
    # the FC's own table size (PARAM_VALUE param_count): the table may differ from this
    # process's import while colleagues edit fc/params/table.py
    n_params = len(ParamStore(None))
    kills = 0
    sets_sent = 0
    for round_ in range(8):
        gcs_port, local = free_ports(2)
        proc = _start_fc(tmp_path, parm, gcs_port, local)
        gcs = Gcs(gcs_port, ("127.0.0.1", local))
        try:
            assert gcs.recv("HEARTBEAT", 10.0) is not None
            before = read_parm(parm)[0] if parm.exists() else None
            # the storm: every PARAM_SET is accepted, and each one rewrites the file
            deadline = time.monotonic() + float(rng.uniform(0.2, 0.8))
            i = 0
            while time.monotonic() < deadline:
                v = float(rng.uniform(spec.min, spec.max))
                gcs.send(mavlink.MAVLink_param_set_message(
                    1, 1, b"COM_OF_LOSS_T", v, mavlink.MAV_PARAM_TYPE_REAL32))
                i += 1
                if i % 20 == 0:
                    counts = [m.param_count for m in gcs.poll()  # type: ignore[attr-defined]
                              if m.get_type() == "PARAM_VALUE"]  # type: ignore[attr-defined]
                    n_params = counts[-1] if counts else n_params
            sets_sent += i
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
            kills += 1
        finally:
            gcs.close()
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        values, problems = read_parm(parm)
        assert problems == [], f"round {round_}: {problems}"
        assert len(values) == n_params, f"round {round_}: {len(values)} of {n_params} parameters"
        # the FC's own loader, in this process (a process start-up per round cost ~1 s)
        refused = ParamStore(parm).load()
        assert refused == [], f"round {round_}: the file does not load cleanly: {refused}"
        assert spec.min <= values["COM_OF_LOSS_T"] <= spec.max
        if before is not None:
            # everything but the stormed parameter is exactly as before
            for k, v in before.items():
                if k != "COM_OF_LOSS_T":
                    assert values[k] == v, (round_, k)
    leftovers = sorted(p.name for p in tmp_path.glob("fc.parm.*.tmp"))
    record("param_kill", {"kills": kills, "param_sets_sent": sets_sent,
                          "files_checked": kills, "temp_files_left": len(leftovers)})
