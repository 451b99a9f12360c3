"""The estimator path end to end: simulator and flight controller as real processes in
lockstep (tools/sitl_launch.py --attitude-source estimator), the loop closed on HIL_SENSOR."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from analysis.estimation import estimator_error
from analysis.flightlog import load_flight
from protocol.tlog import read_tlog

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "tools" / "sitl_launch.py"


def test_the_loop_settles_on_the_estimator_path(tmp_path: Path) -> None:
    scen = tmp_path / "steps.toml"
    scen.write_text(
        'name = "estimator steps"\nthrust = 0.52\n'
        "[[event]]\nt = 0.2\narm = true\n"
        "[[event]]\nt = 1.0\neuler_deg = [30, 0, 0]\n"
        "[[event]]\nt = 2.5\neuler_deg = [0, -20, 90]\n"
        "[[event]]\nt = 4.5\ndisarm = true\n"
    )
    result = subprocess.run(
        [sys.executable, str(LAUNCH), "--scenario", str(scen), "--can", "none", "--json",
         "--attitude-source", "estimator", "--log-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout)
    assert report["settled"] is True and len(report["steps"]) == 2
    for step in report["steps"]:
        assert step["final_error_deg"] < 1.0  # judged on the simulator's truth
        assert step["overshoot_deg"] <= 0.02 * step["step_deg"]
    est = report["estimator"]
    assert est["rms_deg"] < 0.5 and est["samples"] > 100
    tlog = Path(report["tlog"])
    flight = load_flight(tlog)
    assert flight.attitude_source.startswith("HIL_STATE_QUATERNION")
    assert flight.t_estimate is not None and estimator_error(flight) is not None
    # every HIL_SENSOR the flight controller received is in its log, at the IMU rate
    data = read_tlog(tlog, ("HIL_SENSOR", "ATTITUDE_QUATERNION", "HIL_STATE_QUATERNION",
                            "STATUSTEXT"))
    hs = data["HIL_SENSOR"]
    t = np.unique(hs["time_usec"]) * 1e-6
    assert np.all(hs.compid == 51)
    assert len(t) >= 0.99 * 1000 * (t[-1] - t[0])
    assert np.allclose(np.diff(t), 0.001)
    # the simulator sent no attitude: the only ATTITUDE_QUATERNION is the FC's estimate
    assert np.all(data["ATTITUDE_QUATERNION"].compid == 1)
    texts = [str(x) for x in data["STATUSTEXT"]["text"]]
    assert "EKF: attitude initialized" in texts
    assert not any("Sensor failure" in x or "Failsafe" in x for x in texts)
