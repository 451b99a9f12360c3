"""Lost links and dead processes, end to end with real processes on loopback.

- A lossy link (tools/lossy_proxy.py between FC and simulator, real time): loss, duplication,
  reordering and jitter; every step of a short demo still settles (slower: reported).
- Lockstep through the proxy with lost packets: no deadlock, no drift (one period per applied
  command, every period flown once).
- The simulator killed mid-flight: the FC notices within 0.5 s, disarms with zero motors, tells
  the ground station; the simulator restarted: the pair recovers and re-arms, FC not restarted.
- The FC killed mid-flight: the simulator's rotors spin down after the ESC timeout (MAVLink and
  DroneCAN paths).
- A SET_ATTITUDE_TARGET stream that stops: STABILIZED, level target, reported.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from analysis.flightlog import load_flight  # noqa: E402
from analysis.steps import step_metrics  # noqa: E402
from geometry import quaternion as qm  # noqa: E402
from protocol.tlog import read_tlog  # noqa: E402
from tests.reliability_util import (  # noqa: E402
    Gcs,
    angle_deg,
    fc_argv,
    fc_summary,
    free_ports,
    processes,
    record,
    sim_argv,
    sim_summary,
    write_scenario,
)

ROOT = Path(__file__).resolve().parent.parent
PROXY = str(ROOT / "tools" / "lossy_proxy.py")
DEMO_EVENTS = ["t = 0.2\narm = true", "t = 0.5\neuler_deg = [30, 0, 0]",
               "t = 2.5\neuler_deg = [0, -30, 0]", "t = 4.5\neuler_deg = [0, 0, 60]",
               "t = 6.5\neuler_deg = [0, 0, 0]"]


def _settling(tlog: Path) -> list[float | None]:
    f = load_flight(tlog)
    steps = step_metrics(f.t, f.q, f.t_target, f.q_target, f.w, f.t_motors, f.motors)
    return [s.settling_time_s for s in steps]


def _proxy_argv(listen: int, target: int, stats: Path, seed: int, *faults: str) -> list[str]:
    return [PROXY, "--listen", str(listen), "--target", str(target), "--seed", str(seed),
            "--stats", str(stats), *faults]


# 1 s per step: through a jittery link the FC derates the law, and the slowest step of the six
# links takes about 0.55 s (docs/RELIABILITY.md), so each step must settle within 1 s
LOSSY_EVENTS = ["t = 0.2\narm = true", "t = 0.5\neuler_deg = [30, 0, 0]",
                "t = 1.5\neuler_deg = [0, -30, 0]", "t = 2.5\neuler_deg = [0, 0, 0]"]
LOSSY_STEP_S = 1.0
#: a run is judged only when no process of the pair stopped for this long: the FC sent no
#: command for STALL_S of wall clock, well above the proxy's worst delay (20 ms of jitter plus
#: 5 ms of reordering; the largest gaps seen on a quiet machine were 13-23 ms, 50 ms once at
#: load 6). A held command for 70 ms (load 15) tipped a settled vehicle 7.5 degrees. A run with
#: such a stall of the machine in which a step did not settle is flown again with the same
#: seed, at most LOSSY_ATTEMPTS times in all: a defect of the loop fails every time.
STALL_S = 0.04
LOSSY_ATTEMPTS = 3
CLEAN = "clean (proxy, no faults)"
LOSSY = {
    CLEAN: [],
    "10% loss, 5% dup, 5% reorder": ["--loss", "10", "--dup", "5", "--reorder", "5"],
    "30% loss, 5% dup, 5% reorder": ["--loss", "30", "--dup", "5", "--reorder", "5"],
    "20 ms jitter": ["--jitter-ms", "20"],
}
#: loss (or duplication) together with 20 ms of jitter: without the FC's link-delay
#: compensation (fc/link/latency.py) the loop rang (bursts up to ~20 deg) and steps did not settle
LOSSY_AND_JITTER = {
    "10% loss, 5% dup, 5% reorder, 20 ms jitter": ["--loss", "10", "--dup", "5", "--reorder",
                                                   "5", "--jitter-ms", "20"],
    "30% loss, 5% dup, 5% reorder, 20 ms jitter": ["--loss", "30", "--dup", "5", "--reorder",
                                                   "5", "--jitter-ms", "20"],
}

Runs = dict[str, tuple[list[float | None], dict[str, object]]]


def _largest_command_gap_s(tlog: Path) -> float:
    """The longest wall-clock silence, s, between the FC's consecutive HIL_ACTUATOR_CONTROLS
    (its own tlog): the FC answers every telemetry sample, so a stall of either process (or of
    the whole machine) shows here."""
    acts = read_tlog(tlog, {"HIL_ACTUATOR_CONTROLS"})["HIL_ACTUATOR_CONTROLS"]
    ours = (acts["sysid"] == 1) & (acts["compid"] == 1)
    t = np.sort(acts["timestamp_us"][ours]) * 1e-6
    return float(np.diff(t).max()) if len(t) > 1 else math.inf


def _fly_lossy_once(run: Path, faults: list[str], seed: int) -> tuple[list[float | None], float]:
    run.mkdir()
    scen = write_scenario(run / "demo.toml", LOSSY_EVENTS, settle_s=LOSSY_STEP_S)
    sim_port, proxy_port, gcs_port = free_ports(3)
    with processes(run) as procs:
        procs.start("sim", sim_argv(sim_port, lockstep=False))
        procs.start("proxy", _proxy_argv(proxy_port, sim_port, run / "proxy.json",
                                         seed, *faults))
        time.sleep(0.3)
        fc = procs.start("fc", fc_argv(proxy_port, f"{gcs_port}:0", run, "--scenario",
                                       str(scen), lockstep=False))
        fc.wait(60)
        assert fc.returncode == 0, procs.logs()
        procs.stop("proxy")
        procs.stop("sim")
    settle = _settling(run / "fc.tlog")
    assert len(settle) == 3, settle
    return settle, _largest_command_gap_s(run / "fc.tlog")


#: links flown at the same time: one (two pairs at once on a loaded 2-core machine made steps
#: miss the band with no stall to show for it)
LOSSY_CONCURRENT = 1


def _fly_lossy(tmp_path: Path, configs: dict[str, list[str]], seed: int) -> Runs:
    """Each link flown in real time, one after the other; a run in which a step did not
    settle is flown again only when the machine stalled the pair for ``STALL_S`` or more (same
    seed: same link faults)."""

    def fly(i: int, faults: list[str]) -> tuple[list[float | None], dict[str, object]]:
        tries: list[dict[str, object]] = []
        for attempt in range(LOSSY_ATTEMPTS):
            run = tmp_path / f"run{i}.{attempt}"
            settle, gap = _fly_lossy_once(run, faults, seed + i)
            tries.append({"settling_s": settle, "largest_command_gap_s": round(gap, 3)})
            if all(s is not None for s in settle) or gap < STALL_S:
                break
        stats = json.loads((run / "proxy.json").read_text())
        return settle, {**stats, "attempts": tries}

    with ThreadPoolExecutor(LOSSY_CONCURRENT) as pool:
        futures = {name: pool.submit(fly, i, faults)
                   for i, (name, faults) in enumerate(configs.items())}
        return {name: f.result() for name, f in futures.items()}


def _ratios(a: list[float | None], b: list[float | None]) -> list[float | None]:
    return [round(x / y, 2) if x is not None and y is not None else None
            for x, y in zip(a, b, strict=True)]


@pytest.fixture(scope="module")
def lossy_runs(tmp_path_factory: pytest.TempPathFactory) -> Runs:
    """Every link of both tests below, flown once (about 5 s each; again after a stall)."""
    return _fly_lossy(tmp_path_factory.mktemp("lossy"), {**LOSSY, **LOSSY_AND_JITTER}, 100)


def _check_and_record(runs: Runs, names: list[str], record_as: str) -> None:
    baseline = runs[CLEAN][0]
    results: dict[str, object] = {}
    for name in names:
        settle, stats = runs[name]
        results[name] = {"settling_s": settle, "slowdown_vs_clean": _ratios(settle, baseline),
                         "proxy": stats}
    record(record_as, results)
    for name in names:
        settle, stats = runs[name]
        assert all(s is not None for s in settle), (
            f"{name}: a step did not settle within {LOSSY_STEP_S} s: {settle}; runs (a run is "
            f"flown again only after a stall of {STALL_S} s or more): {stats['attempts']}")


@pytest.mark.slow
def test_lossy_link_real_time_every_step_still_settles(lossy_runs: Runs) -> None:
    _check_and_record(lossy_runs, list(LOSSY), "lossy_realtime")


@pytest.mark.slow
def test_lossy_link_with_jitter_every_step_still_settles(lossy_runs: Runs) -> None:
    _check_and_record(lossy_runs, [CLEAN, *LOSSY_AND_JITTER], "lossy_jitter_realtime")


@pytest.mark.slow
def test_lockstep_with_lost_packets_neither_deadlocks_nor_drifts(tmp_path: Path) -> None:
    scen = write_scenario(tmp_path / "demo.toml", DEMO_EVENTS[:3], settle_s=1.0)
    sim_port, proxy_port, gcs_port = free_ports(3)
    faults = ["--loss", "5", "--dup", "5", "--reorder", "5", "--drop-first-after", "2000",
              "--drop-count", "20"]
    with processes(tmp_path) as procs:
        procs.start("sim", sim_argv(sim_port, "--tlog", str(tmp_path / "sim.tlog")))
        procs.start("proxy", _proxy_argv(proxy_port, sim_port, tmp_path / "proxy.json", 5,
                                         *faults))
        time.sleep(0.3)
        fc = procs.start("fc", fc_argv(proxy_port, f"{gcs_port}:0", tmp_path, "--scenario",
                                       str(scen)))
        fc.wait(120)  # no deadlock: the run completes
        assert fc.returncode == 0, procs.logs()
        procs.stop("proxy")
        assert procs.stop("sim") == 0
        fcs, sims = fc_summary(procs.log("fc")), sim_summary(procs.log("sim"))
    assert fcs is not None and sims is not None
    stats = json.loads((tmp_path / "proxy.json").read_text())
    dropped = stats["up"]["dropped"] + stats["down"]["dropped"]
    assert dropped > 0 and sims.resends > 0
    # exactly one period per applied command; duplicates and late copies were ignored
    assert sims.periods == sims.applied
    # every period was flown exactly once by the simulator, in order (no drift, no skip)
    acts = read_tlog(tmp_path / "sim.tlog", {"HIL_ACTUATOR_CONTROLS"})["HIL_ACTUATOR_CONTROLS"]
    t_ms = np.unique(acts["time_usec"] // 1000)
    assert len(t_ms) == sims.applied
    assert np.all(np.diff(t_ms) == 2), "a period was skipped"
    settle = _settling(tmp_path / "fc.tlog")
    assert settle and all(s is not None for s in settle), settle
    record("lockstep_drops", {"proxy": stats, "sim_resends": sims.resends,
                              "sim_periods": sims.periods, "commands_applied": sims.applied,
                              "stale_ignored": sims.stale, "fc_steps": fcs.steps,
                              "settling_s": settle})


def _arm(gcs: Gcs) -> None:
    gcs.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                  0, 1, 0, 0, 0, 0, 0, 0))
    ack = gcs.recv("COMMAND_ACK", 5.0, lambda m: m.command == 400)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, ack


@pytest.mark.slow
def test_simulator_killed_mid_flight_and_restarted(tmp_path: Path) -> None:
    sim_port, gcs_port, fc_local = free_ports(3)
    with processes(tmp_path) as procs:
        procs.start("sim", sim_argv(sim_port, lockstep=False))
        time.sleep(0.2)
        procs.start("fc", fc_argv(sim_port, f"{gcs_port}:{fc_local}", tmp_path,
                                  lockstep=False))
        gcs = Gcs(gcs_port, ("127.0.0.1", fc_local))
        try:
            assert gcs.recv("ATTITUDE", 10.0) is not None, procs.logs()
            _arm(gcs)
            assert gcs.recv("SERVO_OUTPUT_RAW", 2.0, lambda m: m.servo1_raw > 1000)
            os.killpg(procs.procs["sim"].pid, signal.SIGKILL)
            procs.procs["sim"].wait(5)
            t_kill = time.monotonic()
            st = gcs.recv("STATUSTEXT", 3.0, lambda m: "telemetry lost" in m.text.lower())
            t_told = time.monotonic() - t_kill
            assert st is not None, procs.logs()
            hb = gcs.recv("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1)
            assert hb is not None
            assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.system_status == mavlink.MAV_STATE_CRITICAL
            # arming is refused while the simulator is gone
            gcs.send(mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            ack = gcs.recv("COMMAND_ACK", 3.0)
            assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED
            # the simulator again, on the same port, with a tlog: the FC finds it by itself
            procs.start("sim2", sim_argv(sim_port, "--tlog", str(tmp_path / "sim2.tlog"),
                                         lockstep=False))
            back = gcs.recv("STATUSTEXT", 10.0, lambda m: "back" in m.text.lower())
            assert back is not None, procs.logs()
            hb = gcs.recv("HEARTBEAT", 3.0, lambda m: m.system_status != mavlink.MAV_STATE_CRITICAL
                          and m.get_srcComponent() == 1)
            assert hb is not None
            _arm(gcs)
            assert gcs.recv("SERVO_OUTPUT_RAW", 2.0, lambda m: m.servo1_raw > 1000)
            time.sleep(0.5)
        finally:
            gcs.close()
        assert procs.procs["fc"].poll() is None, "the FC had to be restarted"
        procs.stop("sim2")
        assert procs.stop("fc") == 0
    # the FC's own log: when it noticed, relative to the last telemetry it had
    data = read_tlog(tmp_path / "fc.tlog", {"ATTITUDE_QUATERNION", "STATUSTEXT"})
    aq = data["ATTITUDE_QUATERNION"]
    from_sim = aq["compid"] == 51
    st_rows = data["STATUSTEXT"]
    lost = [t for t, x in zip(st_rows["timestamp_us"], st_rows["text"], strict=True)
            if "telemetry lost" in x.lower()]
    assert lost, "no telemetry-lost STATUSTEXT in the FC's tlog"
    last_before = aq["timestamp_us"][from_sim & (aq["timestamp_us"] < min(lost))].max()
    noticed_s = (min(lost) - last_before) * 1e-6
    assert noticed_s <= 0.5, f"noticed after {noticed_s:.3f} s"
    # the restarted simulator got zero motors, disarmed, until the re-arm; then armed commands
    acts = read_tlog(tmp_path / "sim2.tlog", {"HIL_ACTUATOR_CONTROLS"})["HIL_ACTUATOR_CONTROLS"]
    armed = (acts["mode"] & 128) != 0
    first_armed = int(np.argmax(armed))
    assert first_armed > 0 and armed[first_armed:].all()
    assert np.all(acts["controls"][:first_armed, :4] == 0.0)
    assert np.all(acts["controls"][first_armed + 10:, :4] > 0.0)
    record("kill_sim", {"noticed_after_last_telemetry_s": round(float(noticed_s), 3),
                        "statustext_at_gcs_after_kill_s": round(t_told, 3),
                        "statustext": st.text, "back": back.text,
                        "zero_motor_messages_before_rearm": first_armed})


@pytest.mark.slow
@pytest.mark.parametrize("path", ["mavlink", "can"])
def test_fc_killed_mid_flight_rotors_spin_down(tmp_path: Path, path: str) -> None:
    """Free flight at 50 m, hovering level; SIGKILL the FC. In the simulator's own log, the
    specific force (HIL_STATE_QUATERNION zacc, mG) stays at hover for the ESC timeout (the
    last command is held), then falls to free fall: the rotors have stopped.

    Paced on simulated time, not on the wall clock: the FC is killed once its telemetry (stamped
    with the simulator's time) shows it armed at ``KILL_AT_S``, and the simulator then runs to
    its ``--duration`` and exits by itself, however slowly a loaded machine gets there."""
    sim_port, gcs_port = free_ports(2)
    scen = write_scenario(tmp_path / "hover.toml", ["t = 0.2\narm = true",
                                                    "t = 0.3\neuler_deg = [0, 0, 0]"],
                          duration_s=3600.0)
    hub = None
    kill_at_s, sim_duration_s = 2.0, 4.0  # simulated s: 1.8 s of hover, then up to 2 s
    sim_extra = ["--altitude", "50", "--tlog", str(tmp_path / "sim.tlog"), "--truth-divider", "1",
                 "--duration", str(sim_duration_s)]
    fc_extra = ["--scenario", str(scen)]
    if path == "can":
        from protocol.canbus import start_hub

        hub = start_hub()
        sim_extra += ["--can", hub.spec, "--actuators", "can"]
        fc_extra += ["--can", hub.spec]
    esc_timeout = 0.1
    try:
        with processes(tmp_path) as procs:
            procs.start("sim", sim_argv(sim_port, *sim_extra, lockstep=False, stand=False))
            time.sleep(0.3)
            # hover thrust, no tilt compensation needed when level
            procs.start("fc", fc_argv(sim_port, f"{gcs_port}:0", tmp_path, *fc_extra,
                                      lockstep=False))
            gcs = Gcs(gcs_port)
            try:
                hb = gcs.recv("HEARTBEAT", 30.0, lambda m: m.get_srcComponent() == 1
                              and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                assert hb is not None, "the FC did not arm\n" + procs.logs()
                at = gcs.recv("ATTITUDE", 30.0, lambda m: m.time_boot_ms >= kill_at_s * 1000)
                assert at is not None, procs.logs()
            finally:
                gcs.close()
            assert procs.procs["fc"].poll() is None, procs.logs()
            os.killpg(procs.procs["fc"].pid, signal.SIGKILL)
            procs.procs["fc"].wait(5)
            procs.procs["sim"].wait(60)  # --duration: it stops by itself
            assert procs.stop("sim") == 0, procs.logs()
            sim_log = procs.log("sim")
    finally:
        if hub is not None:
            hub.stop()
    data = read_tlog(tmp_path / "sim.tlog", {"HIL_STATE_QUATERNION", "HIL_ACTUATOR_CONTROLS"})
    hs = data["HIL_STATE_QUATERNION"]
    t = hs["time_usec"] * 1e-6
    zacc = hs["zacc"].astype(float)
    acts = data["HIL_ACTUATOR_CONTROLS"]
    t_last = float(acts["time_usec"].max()) * 1e-6  # the last command the simulator got
    hover = np.median(zacc[(t > t_last - 1.0) & (t < t_last)])
    assert hover < -800, f"not hovering before the kill: {hover} mG"
    held = zacc[(t > t_last) & (t < t_last + esc_timeout - 0.01)]
    assert len(held) and np.all(held < 0.8 * hover), "rotors stopped before the timeout"
    after = (t > t_last + esc_timeout)
    stopped = np.flatnonzero(after & (np.abs(zacc) < 0.05 * abs(hover)))
    assert len(stopped), f"rotors never stopped\n{sim_log[-2000:]}"
    t_stop = float(t[stopped[0]]) - t_last
    assert t.max() > t_last + esc_timeout + 1.5, "the log ends too soon after the kill"
    late = zacc[(t > t_last + esc_timeout + 0.5) & (t < t_last + esc_timeout + 1.5)]
    # (what remains is air drag on the falling body, growing with speed: about 0.1 g after the
    # first second of free fall; no thrust)
    assert len(late) and np.all(np.abs(late) < 0.3 * abs(hover)), "rotors spun up again"
    record(f"kill_fc_{path}", {"esc_timeout_s": esc_timeout, "hover_zacc_mG": float(hover),
                               "thrust_below_5pct_after_last_command_s": round(t_stop, 3)})


@pytest.mark.slow
def test_setpoint_stream_stops_back_to_level(tmp_path: Path) -> None:
    sim_port, gcs_port, fc_local = free_ports(3)
    target = qm.from_euler(math.radians(25.0), math.radians(-10.0), 0.0)
    with processes(tmp_path) as procs:
        procs.start("sim", sim_argv(sim_port, lockstep=False))
        time.sleep(0.2)
        procs.start("fc", fc_argv(sim_port, f"{gcs_port}:{fc_local}", tmp_path,
                                  lockstep=False))
        gcs = Gcs(gcs_port, ("127.0.0.1", fc_local))
        last = [0.0]

        def stream() -> None:
            if time.monotonic() - last[0] >= 0.05:
                gcs.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 7, list(target),
                                                                     0, 0, 0, 0.52))
                last[0] = time.monotonic()

        try:
            assert gcs.recv("ATTITUDE", 10.0) is not None, procs.logs()
            _arm(gcs)
            stream()
            gcs.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                          1, 6, 0, 0, 0, 0, 0))
            assert gcs.recv("HEARTBEAT", 3.0, lambda m: (m.custom_mode >> 16) & 0xFF == 6,
                            stream)
            assert gcs.recv("ATTITUDE_QUATERNION", 5.0, lambda m: angle_deg(
                (m.q1, m.q2, m.q3, m.q4), target) < 2.0, stream), "did not follow the target"
            gcs.collect(0.5, stream)
            # the stream stops
            assert gcs.recv("HEARTBEAT", 3.0, lambda m: (m.custom_mode >> 16) & 0xFF == 7)
            st = gcs.recv("STATUSTEXT", 1.0, lambda m: "lost" in m.text.lower())
            assert st is not None
            assert gcs.recv("ATTITUDE", 3.0, lambda m: math.degrees(
                math.hypot(m.roll, m.pitch)) < 2.0), "did not level"
        finally:
            gcs.close()
        assert procs.stop("fc") == 0
    data = read_tlog(tmp_path / "fc.tlog", {"SET_ATTITUDE_TARGET", "STATUSTEXT",
                                            "ATTITUDE_QUATERNION", "ATTITUDE_TARGET"})
    t_last_sp = data["SET_ATTITUDE_TARGET"]["timestamp_us"].max()
    sts = data["STATUSTEXT"]
    t_trip = min(t for t, x in zip(sts["timestamp_us"], sts["text"], strict=True)
                 if "setpoints lost" in x.lower())
    trip_s = (t_trip - t_last_sp) * 1e-6
    assert 0.5 <= trip_s <= 0.56, f"failsafe after {trip_s:.3f} s (COM_OF_LOSS_T 0.5 s)"
    tgt = data["ATTITUDE_TARGET"]
    after = tgt["timestamp_us"] >= t_trip
    level = qm.from_euler(0.0, 0.0, 0.0)
    assert angle_deg(tuple(tgt["q"][after][0]), level) < 1.0  # the target is level at once
    aq = data["ATTITUDE_QUATERNION"]
    sim_rows = (aq["compid"] == 51) & (aq["timestamp_us"] >= t_trip)
    rolls = []
    for a, b, c, d in zip(aq["q1"][sim_rows], aq["q2"][sim_rows], aq["q3"][sim_rows],
                          aq["q4"][sim_rows], strict=True):
        r, p, _y = qm.to_euler((float(a), float(b), float(c), float(d)))
        rolls.append(math.degrees(math.hypot(r, p)))
    t_rows = aq["timestamp_us"][sim_rows]
    within = np.flatnonzero(np.array(rolls) < 2.0)
    assert len(within)
    level_s = (t_rows[within[0]] - t_trip) * 1e-6
    assert level_s < 0.5, f"level {level_s:.3f} s after the failsafe"
    record("setpoint_loss", {"failsafe_after_last_setpoint_s": round(float(trip_s), 3),
                             "level_within_2deg_after_failsafe_s": round(float(level_s), 3),
                             "statustext": st.text})
