"""The flight core (fc/core.py), the parameter store and its files (fc/params/store.py) and
scenarios (fc/scenario.py), with no socket: times are given, files live in tmp_path."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavparm

from fc.core import AUTO_LOITER, FcConfig, FlightCore, MainMode
from fc.params.store import ParamStore, read_parm, write_parm
from fc.params.table import ParamError
from fc.scenario import (
    SCENARIOS_DIR,
    ScenarioError,
    ScenarioPlayer,
    load_scenario,
    parse_scenario,
)
from geometry import quaternion as qm

ROOT = Path(__file__).resolve().parent.parent
LEVEL = qm.IDENTITY


class Clock:
    """Simulation and wall time for one core, advanced separately when needed."""

    def __init__(self, core: FlightCore) -> None:
        self.core = core
        self.t_sim = 0.0
        self.t_wall = 50.0

    def telemetry(self, q: qm.Quat = LEVEL, seconds: float = 0.01, wall_ratio: float = 1.0):  # type: ignore[no-untyped-def]
        """Telemetry every 2 ms of simulation time; the wall clock runs ``wall_ratio`` as fast."""
        step = None
        for _ in range(max(1, int(round(seconds / 0.002)))):
            self.t_sim += 0.002
            self.t_wall += 0.002 * wall_ratio
            step = self.core.on_attitude(self.t_sim, q, (0.0, 0.0, 0.0), self.t_wall)
        return step


def make_core(**config: float) -> tuple[FlightCore, Clock]:
    store = ParamStore(None)
    core = FlightCore(store.attitude, FcConfig(**config))  # type: ignore[arg-type]
    return core, Clock(core)


# -- arming ------------------------------------------------------------------------------------


def test_arm_refused_without_telemetry() -> None:
    core, _ = make_core()
    ok, reason = core.arm(t_wall=1.0)
    assert not ok and "telemetry" in reason and not core.armed


def test_arm_refused_when_tilted_and_allowed_when_level() -> None:
    core, clk = make_core(arm_max_tilt_deg=20.0)
    clk.telemetry(qm.from_euler(0.0, math.radians(25), 0.0))
    ok, reason = core.arm(clk.t_wall)
    assert not ok and "tilted" in reason
    clk.telemetry(qm.from_euler(math.radians(10), math.radians(-10), 2.0))  # 14 deg, any yaw
    ok, _ = core.arm(clk.t_wall)
    assert ok and core.armed
    assert [e.text for e in core.take_events()] == ["Armed"]


def test_arm_refused_when_telemetry_stale() -> None:
    core, clk = make_core(telemetry_timeout_s=0.3)
    clk.telemetry()
    ok, reason = core.arm(clk.t_wall + 0.31)
    assert not ok and "stale" in reason


def test_arm_in_lockstep_counts_simulated_time_not_the_wall_clock() -> None:
    """Lockstep: a period that took 5 s of wall clock (a loaded machine) leaves the telemetry
    fresh in simulated time, the only clock there; a silent simulator still refuses."""
    core, clk = make_core(telemetry_timeout_s=0.3)
    core.lockstep = True
    clk.telemetry(seconds=0.01, wall_ratio=500.0)  # 1 s of wall clock per 2 ms period
    ok, reason = core.arm(clk.t_wall + 5.0)
    assert ok and core.armed, reason
    core.disarm()
    core.check_failsafes(clk.t_wall + 5.0)  # the simulator silent: telemetry lost
    ok, reason = core.arm(clk.t_wall + 5.0)
    assert not ok and "no attitude telemetry" in reason


def test_lockstep_telemetry_loss_waits_out_a_stall_but_not_a_dead_simulator() -> None:
    """Lockstep: a stall of the simulator costs no simulated time, so a pause longer than
    COM_TEL_LOSS_T (a loaded machine) keeps the vehicle armed; silence past COM_TEL_LOSS_LS
    (a simulator that is gone) still disarms. Real time trips on COM_TEL_LOSS_T."""
    for lockstep in (False, True):
        core, clk = make_core(telemetry_timeout_s=0.3, telemetry_timeout_lockstep_s=3.0)
        core.lockstep = lockstep
        clk.telemetry()
        ok, reason = core.arm(clk.t_wall)
        assert ok, reason
        core.check_failsafes(clk.t_wall + 1.0)
        assert core.armed is lockstep and core.telemetry_lost is not lockstep
        core.check_failsafes(clk.t_wall + 3.1)
        assert not core.armed and core.telemetry_lost


def test_motors_zero_while_disarmed_and_spinning_when_armed() -> None:
    core, clk = make_core()
    step = clk.telemetry()
    assert step.motors == (0.0, 0.0, 0.0, 0.0)
    core.arm(clk.t_wall)
    step = clk.telemetry()
    assert all(m > 0.0 for m in step.motors)
    assert step.thrust_demand == pytest.approx(core.hover)  # level: hover thrust


def test_hover_thrust_is_compensated_for_tilt_and_capped() -> None:
    core, clk = make_core(thrust_tilt_max_deg=60.0, arm_max_tilt_deg=90.0)
    for tilt_deg in (20.0, 45.0, 75.0):
        q = qm.from_euler(math.radians(tilt_deg), 0.0, 0.0)
        core.target.q = q  # hold it there: no torque fight in this check
        clk.telemetry(q)
        core.arm(clk.t_wall)
        step = clk.telemetry(q)
        expected = core.hover / math.cos(math.radians(min(tilt_deg, 60.0)))
        assert step.thrust_demand == pytest.approx(min(1.0, expected), rel=1e-6)
        core.disarm()


# -- failsafes ---------------------------------------------------------------------------------


def test_telemetry_loss_disarms_and_rearm_works_once_back() -> None:
    core, clk = make_core(telemetry_timeout_s=0.3)
    clk.telemetry()
    assert core.arm(clk.t_wall)[0]
    core.take_events()
    core.check_failsafes(clk.t_wall + 0.29)
    assert core.armed, "not before the timeout"
    core.check_failsafes(clk.t_wall + 0.31)
    assert not core.armed and core.telemetry_lost
    texts = [e.text for e in core.take_events()]
    assert any("lost" in t for t in texts)
    clk.t_wall += 0.5
    ok, reason = core.arm(clk.t_wall)
    assert not ok and "telemetry" in reason, "no re-arm while the simulator is silent"
    step = clk.telemetry()
    assert step.motors == (0.0, 0.0, 0.0, 0.0)
    assert any("back" in e.text for e in core.take_events())
    assert core.arm(clk.t_wall)[0] and core.armed


def to_offboard(core: FlightCore, clk: Clock, q: qm.Quat) -> None:
    clk.telemetry()
    assert core.set_mode(MainMode.OFFBOARD)[0]
    core.set_target(q, 0.5, t_sim=clk.t_sim, t_wall=clk.t_wall)
    core.take_events()


TILTED = qm.from_euler(math.radians(15), 0.0, math.radians(30))


def test_setpoint_loss_trips_when_both_clocks_passed_the_timeout() -> None:
    core, clk = make_core(setpoint_timeout_s=0.5)
    to_offboard(core, clk, TILTED)
    clk.telemetry(TILTED, seconds=0.45)
    assert core.main_mode == MainMode.OFFBOARD
    clk.telemetry(TILTED, seconds=0.1)
    assert core.main_mode == MainMode.STABILIZED
    # level, keeping the current yaw
    r, p, y = qm.to_euler(core.target.q)
    assert abs(r) < 1e-9 and abs(p) < 1e-9 and y == pytest.approx(math.radians(30))
    assert core.target.thrust is None
    assert any("lost" in e.text for e in core.take_events())


def test_setpoint_loss_needs_the_wall_clock_too_fast_lockstep() -> None:
    """Lockstep at 20x: 1 s of simulation passes in 50 ms of wall clock: no spurious trip."""
    core, clk = make_core(setpoint_timeout_s=0.5)
    to_offboard(core, clk, TILTED)
    clk.telemetry(TILTED, seconds=1.0, wall_ratio=0.05)
    assert core.main_mode == MainMode.OFFBOARD
    # the stream really stopped: once the wall clock passes the timeout too, it trips
    clk.telemetry(TILTED, seconds=9.0, wall_ratio=0.05)
    assert core.main_mode == MainMode.STABILIZED


def test_setpoint_loss_needs_the_sim_clock_too_slow_lockstep() -> None:
    """Lockstep at 0.1x: 2 s of wall clock are only 0.2 s of simulation: no trip yet."""
    core, clk = make_core(setpoint_timeout_s=0.5)
    to_offboard(core, clk, TILTED)
    clk.telemetry(TILTED, seconds=0.2, wall_ratio=10.0)
    core.check_failsafes(clk.t_wall)
    assert core.main_mode == MainMode.OFFBOARD
    clk.telemetry(TILTED, seconds=0.35, wall_ratio=10.0)
    assert core.main_mode == MainMode.STABILIZED


def test_streamed_setpoints_keep_offboard() -> None:
    core, clk = make_core(setpoint_timeout_s=0.5)
    to_offboard(core, clk, TILTED)
    for _ in range(40):  # 20 Hz for 2 s
        clk.telemetry(TILTED, seconds=0.05)
        core.set_target(TILTED, 0.5, t_sim=clk.t_sim, t_wall=clk.t_wall)
    assert core.main_mode == MainMode.OFFBOARD


def test_hold_and_stabilized_never_time_out() -> None:
    core, clk = make_core(setpoint_timeout_s=0.5)
    to_offboard(core, clk, TILTED)
    assert core.set_mode(MainMode.AUTO, AUTO_LOITER)[0]
    assert core.mode_name() == "HOLD"
    clk.telemetry(TILTED, seconds=2.0)
    assert (core.main_mode, core.sub_mode) == (MainMode.AUTO, AUTO_LOITER)
    assert qm.angle_between(core.target.q, TILTED) < 1e-9, "HOLD keeps the last target"


def test_custom_mode_layout_and_refused_modes() -> None:
    core, _ = make_core()
    assert core.set_mode(MainMode.AUTO, AUTO_LOITER)[0]
    assert core.custom_mode == (AUTO_LOITER << 24) | (MainMode.AUTO << 16)
    for main, sub in ((MainMode.POSCTL, 0), (MainMode.AUTO, 4), (MainMode.MANUAL, 0)):
        ok, reason = core.set_mode(main, sub)
        assert not ok and "not supported" in reason
    assert core.mode_name() == "HOLD"


# -- parameter store and files -----------------------------------------------------------------


def test_store_set_validates_and_changes_nothing_on_refusal() -> None:
    store = ParamStore(None)
    before = store.values()
    for name, value in (
        ("COM_OF_LOSS_T", math.nan),
        ("COM_OF_LOSS_T", 1e9),
        ("NOPE", 1.0),
        ("ATT_CONTROLLER", 0.5),
    ):
        with pytest.raises(ParamError):
            store.set(name, value)
    assert store.values() == before
    store.set("COM_OF_LOSS_T", 0.7)
    assert store.config.setpoint_timeout_s == 0.7


def test_param_file_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "fc.parm"
    store = ParamStore(path)
    store.set("COM_OF_LOSS_T", 0.8)
    store.set("ATT_CONTROLLER", 1)
    store.set("MOT_K_F", 6.1234567e-06)
    store.save()
    again = ParamStore(path)
    assert again.load() == []
    assert again.values() == store.values()
    assert again.value("ATT_CONTROLLER") == 1
    assert [p for p in tmp_path.iterdir() if p.name != "fc.parm"] == [], "no temp file left"


def test_param_file_keeps_its_permissions(tmp_path: Path) -> None:
    path = tmp_path / "fc.parm"
    write_parm(path, {"A": 1.0})
    assert path.stat().st_mode & 0o777 == 0o644
    path.chmod(0o640)
    write_parm(path, {"A": 2.0})
    assert path.stat().st_mode & 0o777 == 0o640


def test_param_file_problems_are_reported_and_good_lines_kept(tmp_path: Path) -> None:
    path = tmp_path / "fc.parm"
    path.write_text(
        "# comment\n"
        "COM_OF_LOSS_T 0.9  # trailing comment\n"
        "COM_ARM_TILT,45\n"
        "ATT_CONTROLLER 0x1\n"
        "COM_TEL_LOSS_T 99\n"  # out of range
        "BROKEN LINE HERE\n"
        "MPC_THR_TILT abc\n"
        "NO_SUCH_PARAM 1\n"
    )
    store = ParamStore(path)
    problems = store.load()
    assert len(problems) == 4, problems
    assert store.value("COM_OF_LOSS_T") == 0.9
    assert store.value("COM_ARM_TILT") == 45.0
    assert store.value("ATT_CONTROLLER") == 1
    assert store.value("COM_TEL_LOSS_T") == ParamStore(None).value("COM_TEL_LOSS_T")


def test_mavproxy_parm_format_both_ways(tmp_path: Path) -> None:
    store = ParamStore(None)
    store.set("COM_OF_LOSS_T", 0.8)
    store.set("ATT_CONTROLLER", 1)
    ours = tmp_path / "ours.parm"
    write_parm(ours, store.values())
    theirs = mavparm.MAVParmDict()
    theirs.load(str(ours))  # MAVProxy's reader
    assert set(theirs) == set(store.names)
    for name in store.names:
        assert theirs[name] == pytest.approx(store.value(name), rel=1e-8)
    # MAVProxy's writer ("%-16.16s %f") back into our reader and store
    saved = tmp_path / "theirs.parm"
    theirs.save(str(saved))
    values, problems = read_parm(saved)
    assert problems == []
    for name in store.names:
        assert values[name] == pytest.approx(store.value(name), abs=5e-7)
    again = ParamStore(saved)
    bad = again.load()
    # %f rounds tiny values (MOT_K_F 5.84e-06 -> 0.000006): still in range, nothing refused
    assert bad == []
    assert again.value("ATT_CONTROLLER") == 1 and again.value("COM_OF_LOSS_T") == 0.8


WRITER = r"""
import os, sys, time
from pathlib import Path
from fc.params.store import write_parm
path = Path(sys.argv[1])
write_parm(path, {f"P{i:07d}": 1.0 for i in range(200_000)})
print("saved", flush=True)
def stall(fd):
    # the second save stops here: its temporary file is written, not yet renamed
    print("mid-save", flush=True)
    time.sleep(60)
os.fsync = stall
write_parm(path, {f"P{i:07d}": 2.0 for i in range(200_000)})
"""


def test_kill_mid_save_leaves_the_old_file_whole(tmp_path: Path) -> None:
    path = tmp_path / "big.parm"
    n = 200_000
    write_parm(path, {f"P{i:07d}": 0.0 for i in range(n)})
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        env=env,
        cwd=str(ROOT),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == b"saved", "the writer did not start"
        assert proc.stdout.readline().strip() == b"mid-save"
        temps = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        assert temps and temps[0].stat().st_size > 0, "the new values are in a temporary file"
        proc.kill()  # SIGKILL in the middle of the save
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        if proc.stdout is not None:
            proc.stdout.close()
    values, problems = read_parm(path)
    assert problems == []
    assert len(values) == n, "the file is whole"
    assert set(values.values()) == {1.0}, "the last complete save, not a mix of two"
    # the next start loads the last complete save and clears the killed save's leftover
    store = ParamStore(path)
    store.load()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


# -- scenarios ---------------------------------------------------------------------------------


def test_shipped_scenarios_load() -> None:
    files = sorted(SCENARIOS_DIR.glob("*.toml"))
    assert len(files) >= 2
    for f in files:
        sc = load_scenario(f)
        assert sc.events and sc.duration_s >= sc.events[-1].t
        for ev in sc.targets():
            assert ev.q is not None and qm.norm(ev.q) == pytest.approx(1.0)


def test_player_releases_events_in_time_order_once() -> None:
    sc = parse_scenario(
        {
            "settle_s": 1.0,
            "event": [
                {"t": 0.0, "arm": True},
                {"t": 1.0, "euler_deg": [0, 0, 90]},
                {"t": 2.0, "disarm": True},
            ],
        }
    )
    assert [e.t for e in sc.events] == [0.0, 1.0, 2.0]
    # out of order is refused, not sorted (issue 17)
    with pytest.raises(ScenarioError, match="must be in time order"):
        parse_scenario({"event": [{"t": 1.0, "arm": True}, {"t": 0.0, "disarm": True}]})
    assert sc.duration_s == 3.0
    yaw = qm.to_euler(sc.events[1].q)[2]  # type: ignore[arg-type]
    assert yaw == pytest.approx(math.pi / 2)
    player = ScenarioPlayer(sc)
    t0 = 100.0  # first telemetry time
    seen = []
    t = t0
    while not player.finished(t):
        seen += [(round(t - t0, 3), e) for e in player.due(t)]
        t += 0.002
    assert [e for _, e in seen] == list(sc.events)
    assert [s for s, _ in seen] == pytest.approx([0.0, 1.0, 2.0], abs=0.0021)
    assert t - t0 == pytest.approx(3.0, abs=0.0021)


@pytest.mark.parametrize(
    "data",
    [
        {},
        {"event": []},
        {"event": [{"arm": True}]},
        {"event": [{"t": -1, "arm": True}]},
        {"event": [{"t": 0}]},
        {"event": [{"t": 0, "arm": True, "disarm": True}]},
        {"event": [{"t": 0, "euler_deg": [1, 2]}]},
        {"event": [{"t": 0, "q": [2, 0, 0, 0]}]},
        {"event": [{"t": 0, "q": [1, 0, 0, 0], "euler_deg": [0, 0, 0]}]},
        {"event": [{"t": 0, "thrust": 1.5}]},
        {"event": [{"t": 0, "euler_deg": [math.nan, 0, 0]}]},
        {"event": [{"t": 0, "arm": "yes"}]},
        {"event": [{"t": 0, "arm": True, "speed": 3}]},
        {"event": [{"t": 5, "arm": True}], "duration_s": 2},
        {"event": [{"t": 5, "arm": True}], "settle_s": -1},
        {"event": [{"t": 0, "arm": True}], "colour": "red"},
    ],
)
def test_bad_scenarios_are_refused(data: dict) -> None:  # type: ignore[type-arg]
    with pytest.raises(ScenarioError):
        parse_scenario(data, "bad.toml")


def test_missing_and_invalid_scenario_files(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("event = [[[")
    with pytest.raises(ScenarioError, match="TOML"):
        load_scenario(bad)
