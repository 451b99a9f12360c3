#!/usr/bin/env python3
"""PX4 v1.16.1's own firmware as the third controller: the SLERP law, the Python PX4 chain
(fc/control/px4/, ATT_CONTROLLER 1) and PX4 SITL, each flown by the launcher in our simulator.

The steps of tools/compare_controllers.py (roll and pitch 10-180 deg, yaw 30-180, 90 and 180
about three fixed random axes, four combined targets), each from rest at level, at PX4's
default rate limits (220 deg/s roll and pitch, 200 yaw; ATT_RATE_MAX 220 for the SLERP law),
on the attitude test stand with the collective at hover: one generated scenario (arm, then per
step: the goal for ``HOLD_S``, level for ``BACK_S``), flown three times in lockstep by
``tools/sitl_launch.py``:

- ``SLERP``: our flight controller, default law;
- ``chain``: our flight controller with ``ATT_CONTROLLER=1`` (PX4's chain in Python);
- ``PX4``: ``--px4 BUILD_DIR``, PX4 SITL through OFFBOARD attitude (tools/px4_offboard.py) on
  the simulator's PX4 link, its allocator and thrust model set from the same vehicle file.

Then free flight: scenarios/freeflight.toml's steps, our flight controller from 50 m in HOLD,
PX4 after a climb to 10 m from the ground (its EKF2 will not start in a fall). Metrics from
analysis/steps.py on the simulator's ground truth for all three. The column ``chain (stepsim)``
is the Python chain in analysis/stepsim.py (in-process, the numbers of docs/CONTROL.md's
tables). Writes docs/CONTROL.md between the PX4-FIRMWARE markers:

    .venv/bin/python tools/compare_px4_firmware.py --px4 BUILD_DIR
    .venv/bin/python tools/compare_px4_firmware.py --load FILE        # re-render only
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from geometry import quaternion as qm  # noqa: E402

HOLD_S = 4.0  # the goal held, s (compare_controllers.DURATION)
BACK_S = 3.0  # level again before the next step, s
THRUST = 0.52  # the Iris's hover as a fraction of maximum thrust (scenarios/default.toml)
BEGIN, END = "<!-- BEGIN PX4 FIRMWARE -->", "<!-- END PX4 FIRMWARE -->"
TOLERANCE = 0.05  # the validation: chain settling time within 5 % of the firmware's


def step_list() -> list[tuple[str, str, qm.Quat]]:
    """(category, name, goal) of tools/compare_controllers.py's nominal steps."""
    from tools.compare_controllers import steps

    return [(s.category, s.name, s.goal) for s in steps()]


def stand_scenario(path: Path) -> list[str]:
    """Write the stand scenario; the step names in flight order."""
    lines = ['name = "PX4 firmware comparison (stand)"',
             f'description = "every compare_controllers step from rest at level, {HOLD_S:g} s"',
             "settle_s = 1.0", f"thrust = {THRUST}", "", "[[event]]", "t = 0.2", "arm = true"]
    names = []
    t = 1.0
    for _cat, name, q in step_list():
        lines += ["", "[[event]]", f"t = {t:.3f}", f"q = [{', '.join(f'{c:.9f}' for c in q)}]",
                  "", "[[event]]", f"t = {t + HOLD_S:.3f}", "euler_deg = [0, 0, 0]"]
        names.append(name)
        t += HOLD_S + BACK_S
    path.write_text("\n".join(lines) + "\n")
    return names


def launch(args: list[str], log_dir: Path, timeout: float = 900.0,
           cache: Path | None = None) -> dict[str, Any]:
    """One launcher run with --json; its JSON (the launcher's exit code in ``exit``). With
    ``cache``: reuse that file's result if it is there (a rerun resumes), else write it."""
    if cache is not None and cache.exists():
        kept: dict[str, Any] = json.loads(cache.read_text())
        return kept
    r = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "sitl_launch.py"), "--json", "--no-progress",
         "--log-dir", str(log_dir), *args],
        capture_output=True, text=True, timeout=timeout, cwd=str(ROOT))
    try:
        out: dict[str, Any] = json.loads(r.stdout)
    except json.JSONDecodeError:
        raise SystemExit(f"compare_px4_firmware: the launcher failed ({r.returncode}): "
                         f"{r.stderr[-2000:]}") from None
    out["exit"] = r.returncode
    if cache is not None:
        cache.write_text(json.dumps(out))
    return out


def goal_steps(out: dict[str, Any], names: list[str]) -> dict[str, dict[str, Any]]:
    """The steps to each goal (every other step: the others go back to level), by name."""
    steps = out["steps"]
    if len(steps) != 2 * len(names):
        raise SystemExit(f"compare_px4_firmware: {len(steps)} steps in {out.get('tlog')}, "
                         f"expected {2 * len(names)}")
    return {n: steps[2 * i] for i, n in enumerate(names)}


def stepsim_chain(names: list[str]) -> dict[str, float | None]:
    """Settling times of the Python chain in analysis/stepsim.py, nominal, at the parameters
    the launcher's runs fly (the defaults: 220 deg/s roll and pitch, MC_YAWRATE_MAX 200).
    compare_controllers.py's tables set MC_YAWRATE_MAX to the roll limit too (220), which
    changes the large yaw steps: yaw 90 settles in 2.08 s there against 1.39 s at 200, its
    overshoot decaying along the 2-deg band's edge."""
    from analysis.stepsim import Case, StepJob, fly_batch, params_for_vehicle
    from sitl.vehicle import load_vehicle
    from tools.compare_controllers import DURATION, steps

    v = load_vehicle("iris")
    by = {s.name: s for s in steps()}
    jobs = [StepJob(v, params_for_vehicle(v, overrides={"ATT_CONTROLLER": 1}), qm.IDENTITY,
                    by[n].goal, Case(), seed=17, bound_rate_max=math.radians(220))
            for n in names]
    return {n: r.metrics.settling_time_s for n, r in zip(names, fly_batch(jobs, DURATION),
                                                         strict=True)}


def thr_mdl_fac() -> float:
    """The THR_MDL_FAC PX4 is given for the Iris (sitl/px4_params.py's fit to our motor)."""
    from sitl.px4_params import px4_params
    from sitl.vehicle import load_vehicle

    return float(px4_params(load_vehicle("iris"))["THR_MDL_FAC"])


def on_estimate(tlog: str) -> list[dict[str, Any]]:
    """The steps of a PX4 run judged on PX4's own attitude (its EKF2's ATTITUDE_QUATERNION,
    what its controller steers on) instead of the simulator's truth."""
    from analysis.flightlog import load_flight
    from analysis.report import analyze, step_rows

    flight = load_flight(tlog, prefer_component=None)
    return step_rows(analyze(flight, "PX4 (its estimate)"))


def same_steps(by_key: dict[Any, dict[str, Any]],
               rows: list[dict[str, Any]]) -> dict[Any, dict[str, Any]]:
    """For each step of ``by_key`` (judged on the truth), the row of ``rows`` (judged on the
    estimate) that starts at the same time (the same target change: within 1 ms); a step the
    estimate's analysis left out (no estimate sample at its start) gets settling None."""
    out: dict[Any, dict[str, Any]] = {}
    for key, st in by_key.items():
        t0 = st["t_start_s"]
        match = [r for r in rows if abs(r["t_start_s"] - t0) <= 1e-3]
        out[key] = match[0] if match else dict(st, settling_time_s=None)
    return out


def run(build: str, work: Path, instance: int = 6) -> dict[str, Any]:
    t0 = time.perf_counter()
    scen = work / "stand.toml"
    names = stand_scenario(scen)
    res: dict[str, Any] = {"names": names, "stand": {}, "free": {}}
    fac = f"THR_MDL_FAC={thr_mdl_fac()}"
    chain = ["--param", "ATT_CONTROLLER=1"]
    px4_like = ["--param", fac, "--param", "ATT_PX4_ORDER=1", "--sim-rate", "250"]
    runs = {"SLERP": ["--scenario", str(scen)],
            "chain0": ["--scenario", str(scen), *chain],
            "chainfac": ["--scenario", str(scen), *chain, "--param", fac],
            "chain": ["--scenario", str(scen), *chain, *px4_like],
            "PX4": ["--scenario", str(scen), "--px4", build, "-i", str(instance)]}
    for ctl, argv in runs.items():
        out = launch(argv, work / "logs", cache=work / f"stand_{ctl}.json")
        res["stand"][ctl] = {"tlog": out["tlog"], "exit": out["exit"],
                             "steps": goal_steps(out, names),
                             "wall_s": out.get("wall_time_s"), "sim_s": out.get("sim_time_s")}
        print(f"compare_px4_firmware: stand, {ctl}: {out['tlog']}", file=sys.stderr)
    res["stand"]["PX4 estimate"] = {"steps": same_steps(
        res["stand"]["PX4"]["steps"], on_estimate(res["stand"]["PX4"]["tlog"]))}
    ff = str(ROOT / "scenarios" / "freeflight.toml")
    fruns = {"SLERP": ["--scenario", ff, "--free-flight"],
             "chain0": ["--scenario", ff, "--free-flight", *chain],
             "chainfac": ["--scenario", ff, "--free-flight", *chain, "--param", fac],
             "chain": ["--scenario", ff, "--free-flight", *chain, *px4_like],
             "PX4": ["--scenario", ff, "--free-flight", "--altitude", "10", "--px4", build,
                     "-i", str(instance)]}
    for ctl, argv in fruns.items():
        out = launch(argv, work / "logs", cache=work / f"free_{ctl}.json")
        res["free"][ctl] = {"tlog": out["tlog"], "exit": out["exit"], "steps": out["steps"]}
        print(f"compare_px4_firmware: free flight, {ctl}: {out['tlog']}", file=sys.stderr)
    free_px4 = res["free"]["PX4"]["steps"]
    est = same_steps(dict(enumerate(free_px4)), on_estimate(res["free"]["PX4"]["tlog"]))
    res["free"]["PX4 estimate"] = {"steps": [est[i] for i in range(len(free_px4))]}
    res["thr_mdl_fac"] = thr_mdl_fac()
    res["stepsim_chain"] = stepsim_chain(names)
    res["wall_s"] = time.perf_counter() - t0
    return res


def _f(x: float | None, fmt: str = "{:.3f}") -> str:
    return "never" if x is None else fmt.format(x)


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b <= 0 else a / b


def _settle(res: dict[str, Any], part: str, ctl: str, key: Any) -> float | None:
    v: float | None = res[part][ctl]["steps"][key]["settling_time_s"]
    return v


def _validation(pairs: list[tuple[float | None, float | None]]) -> tuple[int, int, float]:
    """(steps within TOLERANCE, steps both settled, largest |ratio - 1|)."""
    within = both = 0
    worst = 0.0
    for a, b in pairs:
        r = _ratio(a, b)
        if r is None:
            continue
        both += 1
        worst = max(worst, abs(r - 1.0))
        within += abs(r - 1.0) <= TOLERANCE + 1e-12
    return within, both, worst


def render(res: dict[str, Any], build_note: str) -> str:
    names: list[str] = res["names"]
    fac = res.get("thr_mdl_fac", math.nan)
    out = [BEGIN, "",
           "Generated by `.venv/bin/python tools/compare_px4_firmware.py --px4 BUILD_DIR "
           "--work DIR` (ten launcher runs, about 12 minutes on this 2-core machine when it "
           f"is shared; each run is kept in DIR, so a rerun resumes{build_note}). Settling "
           "time to 2 deg, s. "
           "Our flight controller: `SLERP`; `chain 0` the Python chain as in the tables above "
           f"(`THR_MDL_FAC` 0, 500 Hz); `+THR` with `THR_MDL_FAC` {fac:g} (the thrust model "
           "PX4 is given for this vehicle); `chain` also in PX4's module order "
           "(`ATT_PX4_ORDER` 1) at PX4's 250 Hz (`--sim-rate 250`). `PX4`: the firmware "
           "judged on the simulator's truth; `PX4 est` judged on its own EKF2 attitude (what "
           "its controller steers on). `stepsim`: `chain 0` in analysis/stepsim.py. "
           "`chain/PX4 est` is the 5 % validation. Overshoot in % of the step, great-circle "
           "deviation in deg.", "",
           "### Test stand, every step from rest at level, 220 deg/s", "",
           "| step | SLERP | chain 0 | +THR | chain | PX4 | PX4 est | stepsim | chain/PX4 est | "
           "over % chain / PX4 | gc dev chain / PX4 |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    pairs = []
    for n in names:
        t = {c: _settle(res, "stand", c, n) for c in ("SLERP", "chain0", "chainfac", "chain",
                                                        "PX4", "PX4 estimate")}
        r = _ratio(t["chain"], t["PX4 estimate"])
        pairs.append((t["chain"], t["PX4 estimate"]))
        m = {c: res["stand"][c]["steps"][n] for c in ("chain", "PX4")}
        over = " / ".join(
            f"{100.0 * m[c]['overshoot_deg'] / max(m[c]['step_deg'], 1e-9):.1f}"
            for c in ("chain", "PX4"))
        gc = " / ".join(f"{m[c]['max_great_circle_deviation_deg']:.1f}" for c in ("chain", "PX4"))
        out.append(f"| {n} | {_f(t['SLERP'])} | {_f(t['chain0'])} | {_f(t['chainfac'])} | "
                   f"{_f(t['chain'])} | {_f(t['PX4'])} | {_f(t['PX4 estimate'])} | "
                   f"{_f(res['stepsim_chain'].get(n))} | {_f(r, '{:.3f}')} | {over} | {gc} |")
    within, both, worst = _validation(pairs)
    out += ["", f"Stand: the chain within {100 * TOLERANCE:g} % of the firmware (on its "
            f"estimate) on {within} of {both} steps both settled ({len(names)} steps); the "
            f"largest difference {100 * worst:.1f} %.", "",
            "### Free flight (scenarios/freeflight.toml)", "",
            "| step | target | SLERP | chain 0 | +THR | chain | PX4 | PX4 est | chain/PX4 est |",
            "|---|---|---|---|---|---|---|---|---|"]
    fr = res["free"]
    ctls = ("SLERP", "chain0", "chainfac", "chain", "PX4", "PX4 estimate")
    n_free = min(len(fr[c]["steps"]) for c in ctls)
    fpairs = []
    for i in range(n_free):
        t = {c: _settle(res, "free", c, i) for c in ctls}
        fpairs.append((t["chain"], t["PX4 estimate"]))
        tgt = fr["PX4"]["steps"][i].get("target", "")
        out.append(f"| {i + 1} | {tgt} | {_f(t['SLERP'])} | {_f(t['chain0'])} | "
                   f"{_f(t['chainfac'])} | {_f(t['chain'])} | {_f(t['PX4'])} | "
                   f"{_f(t['PX4 estimate'])} | "
                   f"{_f(_ratio(t['chain'], t['PX4 estimate']), '{:.3f}')} |")
    within, both, worst = _validation(fpairs)
    out += ["", f"Free flight: within {100 * TOLERANCE:g} % on {within} of {both} steps; the "
            f"largest difference {100 * worst:.1f} %.", "", END]
    return "\n".join(out)


def write_doc(text: str, doc: Path) -> None:
    src = doc.read_text()
    if BEGIN in src and END in src:
        head, rest = src.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        doc.write_text(head + text + tail)
    else:
        doc.write_text(src.rstrip("\n") + "\n\n## PX4 v1.16.1's firmware as the third "
                       "controller\n\n" + text + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--px4", metavar="BUILD_DIR", help="PX4 v1.16.1 SITL build")
    p.add_argument("--save", type=Path, help="keep the flown results (JSON)")
    p.add_argument("--load", type=Path, help="re-render saved results, fly nothing")
    p.add_argument("--doc", type=Path, default=ROOT / "docs" / "CONTROL.md")
    p.add_argument("--no-doc", action="store_true", help="print the tables only")
    p.add_argument("--work", type=Path, default=None, help="logs and scenario (default tmp)")
    a = p.parse_args(argv)
    if a.load:
        res = json.loads(a.load.read_text())
    else:
        if not a.px4:
            p.error("--px4 BUILD_DIR is needed to fly (or --load FILE)")
        from tools.px4_fly import build_problem

        if (why := build_problem(Path(a.px4))) is not None:
            print(f"compare_px4_firmware: --px4: {why}", file=sys.stderr)
            return 2
        work = a.work or Path(tempfile.mkdtemp(prefix="px4cmp_"))
        res = run(a.px4, work)
        if a.save:
            a.save.write_text(json.dumps(res, indent=1))
    text = render(res, "")
    print(text)
    if not a.no_doc:
        write_doc(text, a.doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
