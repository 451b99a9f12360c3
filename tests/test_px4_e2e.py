"""Real PX4 v1.16.1 SITL flies our simulator (``python -m sitl --px4``; docs/PX4_SITL.md).

Each test starts our simulator and the PX4 binary (none_iris, instance 3 or 4, its working
directory under pytest's tmp_path), arms PX4 in OFFBOARD from a pymavlink ground station on
its ground-station port (UDP 18570 + N) and checks the flight against the ground truth the
simulator logged (its .tlog of what it sent PX4). They skip, saying why, where no PX4 build
is present (CI has none): set ``PX4_BUILD_DIR`` to a px4_sitl_default build.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from protocol.tlog import read_tlog
from tests.px4_util import Gcs, px4_build_dir, px4_in_our_simulator, tilt_deg, why_no_px4

#: simulated time to wait before arming, s
ARM_AFTER_S = 10.0

pytestmark = pytest.mark.skipif(px4_build_dir() is None, reason=why_no_px4() or "no PX4")


def _truth(tlog: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time s, quaternions (w, x, y, z), altitude above home m) the simulator sent PX4."""
    h = read_tlog(tlog, ["HIL_STATE_QUATERNION"])["HIL_STATE_QUATERNION"]
    t = np.asarray(h.fields["time_usec"], dtype=float) * 1e-6
    q = np.asarray(h.fields["attitude_quaternion"], dtype=float)
    alt = np.asarray(h.fields["alt"], dtype=float) * 1e-3 - 488.0
    return t, q, alt


def _summary(sim_log: Path) -> str:
    text = sim_log.read_text(errors="replace")
    m = re.search(r"PX4 link: .*", text)
    assert m, f"no summary in the simulator's log:\n{text[-2000:]}"
    return m.group(0)


def _check_lockstep(sim_log: Path) -> None:
    """Every period answered in step, but for the few answers PX4 itself skips at times
    (docs/PX4_SITL.md: three at the OFFBOARD switch in 3 of 18 runs); a broken lockstep
    misses thousands."""
    summary = _summary(sim_log)
    m = re.search(r"(\d+) lockstep timeouts", summary)
    assert m and int(m.group(1)) <= 3, summary


def _fly(tmp_path: Path, instance: int, sim_args: list[str], thrust: float,
         hold_s: float) -> tuple[float, Gcs]:
    with px4_in_our_simulator(instance, tmp_path, *sim_args, "--tlog",
                              str(tmp_path / "sim.tlog")) as (_sim, px4):
        gcs = Gcs(instance).start()
        try:
            gcs.wait_heartbeat(30)
            # let EKF2 converge first: armed at 4-5 s of simulated time, 2 runs in 5 showed
            # estimate errors up to 12 deg during the first fast rotation; armed after 12 s,
            # none over 1 deg in 4 (docs/PX4_SITL.md)
            gcs.wait_sim_time(ARM_AFTER_S)
            t_arm = gcs.arm_offboard(thrust)
            gcs.wait_sim_time(t_arm + hold_s)
        finally:
            gcs.close()
        out = px4.output()
    assert "Ready for takeoff" in out, out[-3000:]  # commander: every preflight check passed
    assert "Preflight Fail" not in out and "preflight" not in " ".join(gcs.statustexts).lower()
    # when the armed flag reached the simulator (HIL_ACTUATOR_CONTROLS mode), simulation time
    m = re.search(r"PX4 armed at t=([0-9.]+) s", (tmp_path / "sim.log").read_text())
    assert m, (tmp_path / "sim.log").read_text()[-2000:]
    t_sim = float(m.group(1))
    assert t_sim <= t_arm + 0.1  # the ground station saw it afterwards
    return t_sim, gcs


def test_px4_levels_the_test_stand_from_a_tilt(tmp_path: Path) -> None:
    """On the test stand, tilted 15 deg roll and -10 deg pitch at start: PX4's EKF2 aligns on
    our sensors, it arms in OFFBOARD and its attitude loop brings the body level and holds it
    (truth within 1 deg); its estimate agrees with the truth."""
    t_arm, gcs = _fly(tmp_path, 3, ["--stand", "--attitude=15,-10,0"], 0.5, 4.0)
    t, q, _ = _truth(tmp_path / "sim.tlog")
    before = q[(t > t_arm - 1.0) & (t < t_arm - 0.5)]
    assert min(tilt_deg(tuple(x)) for x in before) > 15.0  # still tilted before arming
    late = (t > t_arm + 2.0) & (t < t_arm + 4.0)
    assert late.sum() > 100
    worst = max(tilt_deg(tuple(x)) for x in q[late])
    assert worst < 1.0, f"tilted {worst:.2f} deg"
    est = [tilt_deg(qq) for ms, qq in gcs.attitudes if t_arm + 2.0 < ms / 1000 < t_arm + 4.0]
    assert est and max(est) < 1.0, f"estimate tilted {max(est, default=-1):.2f} deg"
    _check_lockstep(tmp_path / "sim.log")


def test_px4_climbs_level_in_free_flight(tmp_path: Path) -> None:
    """Free flight from the ground, OFFBOARD level attitude at a little more than hover
    thrust: PX4 lifts the vehicle off and holds it level (truth within 2 deg) as it climbs."""
    thrust = 0.56  # MPC_THR_HOVER from the vehicle file is 0.52 (sitl/px4_params.py)
    t_arm, gcs = _fly(tmp_path, 4, [], thrust, 5.0)
    t, q, alt = _truth(tmp_path / "sim.tlog")
    assert abs(alt[t < t_arm]).max() < 0.05  # on the ground before arming
    air = (t > t_arm + 1.0) & (t < t_arm + 5.0)
    assert alt[air][-1] > 1.0, f"climbed only {alt[air][-1]:.2f} m"
    worst = max(tilt_deg(tuple(x)) for x in q[air])
    assert worst < 2.0, f"tilted {worst:.2f} deg"
    _check_lockstep(tmp_path / "sim.log")
