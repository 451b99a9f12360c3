"""Why the SLERP law's small yaw steps and random axis A 90 are more than 5 % above the lag-aware
optimum, and what would close them (docs/CONTROL.md, "The limit about any axis").

Variants (the default): flies the Iris yaw 30/60/90/135 deg and random axis A 90 deg at 220 and
720 deg/s for the default gains and each variant of ``--variants``, and prints each settling
time over the optimum of ``--optima`` (free path, and held near the great circle when the file
has it: ``tools/optimal_limit.py --axes --great-circle``), the worst nominal overshoot over
every step of tools/compare_controllers.py at 220/720/1000 deg/s, its worst great-circle
deviation, and the worst overshoot over its robustness steps and cases. A variant is
``NAME=VALUE[,NAME=VALUE]`` of the parameter table; ``yaw_margin=M`` (not a parameter: emulated
here by wrapping the law) plans the braking curve with ``ATT_ACC_MARGIN + (M - ATT_ACC_MARGIN)
b_z^2`` instead of ``ATT_ACC_MARGIN`` (``b`` the step's body eigen-axis): more of the authority
about yaw only.

    .venv/bin/python tools/yaw_step_probe.py
    .venv/bin/python tools/yaw_step_probe.py --variants ";ATT_ACC_MARGIN=0.95;yaw_margin=0.95"
    .venv/bin/python tools/yaw_step_probe.py --trace "yaw 30" --law ATT_YAW_MARGIN=0

``--trace STEP`` (needs casadi; one IPOPT solve, 1-3 minutes here): STEP at 220 deg/s, the flown
law against the lag-aware optimum with the path held within ``--great-circle`` deg of the great
circle (started from the flown law), every 10 ms: remaining angle, yaw rate, rotor commands.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import analysis.stepsim as stepsim  # noqa: E402
from fc.control.slerp import SlerpAttitudeController  # noqa: E402
from fc.params.table import AttitudeParams, ParamError  # noqa: E402
from geometry import quaternion as qm  # noqa: E402
from geometry.quaternion import Quat, Vec3  # noqa: E402
from sitl.vehicle import load_vehicle  # noqa: E402

DEG = math.pi / 180.0
PROBE_STEPS = (("yaw 30", 220), ("yaw 60", 220), ("axis A 90", 220), ("yaw 30", 720),
               ("yaw 60", 720), ("yaw 90", 720), ("yaw 135", 720))
DEFAULT_VARIANTS = ";ATT_ACC_MARGIN=0.9;ATT_ACC_MARGIN=0.95;yaw_margin=0.9;yaw_margin=0.95"
PSEUDO = "yaw_margin"


class YawMarginLaw(SlerpAttitudeController):
    """The SLERP law with the braking curve planned with ``ATT_ACC_MARGIN + (yaw_margin -
    ATT_ACC_MARGIN) b_z^2`` (``b`` the body eigen-axis of the step); ``yaw_margin =
    ATT_ACC_MARGIN`` is the law itself, bit for bit."""

    def __init__(self, params: AttitudeParams, yaw_margin: float) -> None:
        super().__init__(params)
        self._m0 = self._margin
        self._dm = yaw_margin - self._m0

    def update(self, q: Quat, w_body: Vec3, q_target: Quat, dt: float,
               w_ff: Vec3 = (0.0, 0.0, 0.0)) -> Any:
        e = qm.mul(qm.conj(qm.normalize(q)), qm.normalize(q_target))  # v_b's direction
        s2 = e[1] * e[1] + e[2] * e[2] + e[3] * e[3]
        self._margin = self._m0 + (self._dm * e[3] * e[3] / s2 if s2 > 0.0 else 0.0)
        return super().update(q, w_body, q_target, dt, w_ff)


@contextmanager
def yaw_margin_law(yaw_margin: float | None) -> Iterator[None]:
    """While active, analysis.stepsim builds :class:`YawMarginLaw` for the SLERP law."""
    if yaw_margin is None:
        yield
        return
    old = stepsim.SlerpAttitudeController
    stepsim.SlerpAttitudeController = (  # type: ignore[misc]
        lambda p: YawMarginLaw(p, yaw_margin))
    try:
        yield
    finally:
        stepsim.SlerpAttitudeController = old  # type: ignore[misc]


def parse_variant(var: str) -> tuple[dict[str, float], float | None]:
    """``NAME=VALUE,...`` -> (parameter overrides, yaw margin or None).

    Raises:
        ValueError: a malformed item or a yaw margin outside (0, 1].
    """
    ov: dict[str, float] = {}
    ym = None
    for kv in (x for x in var.split(",") if x.strip()):
        name, sep, val = kv.partition("=")
        if not sep:
            raise ValueError(f"{kv!r} is not NAME=VALUE")
        x = float(val)
        if name.strip() == PSEUDO:
            if not 0.0 < x <= 1.0:
                raise ValueError(f"{PSEUDO} must be in (0, 1], got {x}")
            ym = x
        else:
            ov[name.strip()] = x
    return ov, ym


def _optima(path: Path | None) -> dict[str, dict[str, Any]]:
    if path is None or not path.exists():
        return {}
    try:
        return dict(json.loads(path.read_text())["optima"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"cannot read {path}: {e}") from e


def _variants(a: argparse.Namespace) -> int:
    sys.path.insert(0, str(ROOT / "tools"))
    import compare_controllers as cc

    from analysis.optimal_axes import axes_step_goal, optimum_key

    v = load_vehicle("iris")
    opt = _optima(a.optima)
    head = [f"{n} @{r}" for n, r in PROBE_STEPS]
    print("Settling ms (/ free optimum, / great-circle optimum where known); worst nominal "
          "overshoot and great-circle deviation over every compare_controllers step at "
          "220/720/1000 deg/s; worst overshoot over its robustness steps and cases.\n")
    print("| variant | " + " | ".join(head) + " | within 5 % | nominal os % | nominal gc deg "
          "| robustness os % |")
    print("|---|" + "---:|" * (len(head) + 4))
    by_name = {s.name: s for s in cc.steps()}
    nom_names = [f"{s.name} @{r}" for r in cc.RATES for s in cc.steps()]
    rob_names = [f"{s}, {c.name} @{r}" for r in cc.RATES for c in stepsim.CASES
                 for s in cc.ROBUST_STEPS]
    for var in a.variants.split(";"):
        try:
            ov, ym = parse_variant(var)
            probe, nom, rob = [], [], []
            for name, rate in PROBE_STEPS:
                p = stepsim.params_for_vehicle(v, overrides={"ATT_RATE_MAX": rate, **ov})
                probe.append(stepsim.StepJob(v, p, qm.IDENTITY, axes_step_goal(name)))
            for rate in cc.RATES:
                p = stepsim.params_for_vehicle(v, overrides={"ATT_RATE_MAX": rate, **ov})
                nom += [stepsim.StepJob(v, p, qm.IDENTITY, s.goal) for s in cc.steps()]
                rob += [stepsim.StepJob(v, p, qm.IDENTITY, by_name[s].goal, c, seed=17)
                        for c in stepsim.CASES for s in cc.ROBUST_STEPS]
        except (ValueError, ParamError) as e:
            print(f"bad variant {var!r}: {e}", file=sys.stderr)
            return 2
        with yaw_margin_law(ym):
            res = stepsim.fly_batch(probe + nom + rob, cc.DURATION)
        rp, rn, rr = res[:len(probe)], res[len(probe):len(probe) + len(nom)], res[
            len(probe) + len(nom):]
        cells = [var or "defaults"]
        n_ok = 0
        for (name, rate), r in zip(PROBE_STEPS, rp, strict=True):
            rec = opt.get(optimum_key(name, rate), {})
            c = f"{1000 * r.settling_s:.1f}"
            if "band_time_s" in rec:
                q = r.settling_s / float(rec["band_time_s"])
                n_ok += q <= 1.05
                c += f" ({q:.3f}"
                if "gc_band_time_s" in rec:
                    c += f", {r.settling_s / float(rec['gc_band_time_s']):.3f}"
                c += ")"
            cells.append(c)
        unsettled = sum(1 for r in rn + rr if not math.isfinite(r.settling_s))
        nom_os = max(zip((100 * r.overshoot_frac for r in rn), nom_names, strict=True))
        rob_os = max(zip((100 * r.overshoot_frac for r in rr), rob_names, strict=True))
        cells += [f"{n_ok}/{len(PROBE_STEPS)}" if opt else "-",
                  f"{nom_os[0]:.1f} ({nom_os[1]})",
                  f"{max(r.metrics.max_great_circle_deviation_deg for r in rn):.2f}",
                  f"{rob_os[0]:.1f} ({rob_os[1]})"
                  + (f"; {unsettled} not settled" if unsettled else "")]
        print("| " + " | ".join(cells) + " |", flush=True)
    return 0


def _trace(a: argparse.Namespace) -> int:
    import numpy as np

    from analysis.optimal import OptimalStepError
    from analysis.optimal_axes import AXES_STEPS, axes_step_goal, flown_guess, time_optimal_rotation

    if a.trace not in AXES_STEPS:
        print(f"bad --trace {a.trace!r}: one of {', '.join(AXES_STEPS)}", file=sys.stderr)
        return 2
    v = load_vehicle("iris")
    goal = axes_step_goal(a.trace)
    rate = 220.0
    try:
        guess = flown_guess(v, goal, rate)
        o = time_optimal_rotation(v, goal, rate * DEG, guess, max_iter=a.max_iter,
                                  great_circle_rad=a.great_circle * DEG)
    except OptimalStepError as e:
        print(f"optimum not available: {e}", file=sys.stderr)
        return 2
    try:
        ov, ym = parse_variant(a.law)
        p = stepsim.params_for_vehicle(v, overrides={"ATT_RATE_MAX": rate, **ov})
    except (ValueError, ParamError) as e:
        print(f"bad --law {a.law!r}: {e}", file=sys.stderr)
        return 2
    with yaw_margin_law(ym):
        r = stepsim.fly_step(v, p, qm.IDENTITY, goal, 1.5)
    axis = np.asarray(o.axis)
    print(f"{a.trace} at {rate:g} deg/s: band entry: great-circle optimum (within "
          f"{a.great_circle:g} deg each way, IPOPT {o.status}) {1000 * o.band_time_s:.1f} ms, "
          f"law ({a.law or 'defaults'}) {1000 * r.settling_s:.1f} ms\n")
    print("| t ms | optimum deg to go | optimum deg/s | optimum commands | law deg to go "
          "| law deg/s | law commands |")
    print("|---:|---:|---:|---|---:|---:|---|")
    for k in range(0, int(round(max(o.band_time_s, r.settling_s) / 0.002)) + 6, 5):
        t = k * 0.002
        i = min(int(np.searchsorted(o.t, t - 1e-9)), len(o.t) - 1)
        c = o.commands[min(i, len(o.commands) - 1)]
        kk = min(k, len(r.motors) - 1)
        print(f"| {1000 * t:.0f} | {math.degrees(o.angle_to_goal[i]):.2f} | "
              f"{math.degrees(float(o.w[i] @ axis)):.1f} | "
              + ", ".join(f"{x:.2f}" for x in c) + f" | {r.angle_deg[kk]:.2f} | "
              f"{math.degrees(float(np.asarray(r.w[kk]) @ axis)):.1f} | "
              + ", ".join(f"{x:.2f}" for x in r.motors[kk]) + " |")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", default=DEFAULT_VARIANTS,
                    help="';'-separated NAME=VALUE[,NAME=VALUE] sets ('' = the defaults; "
                         f"{PSEUDO}=M emulated)")
    ap.add_argument("--optima", type=Path, default=ROOT / "docs" / "optimal_axes.json",
                    help="tools/optimal_limit.py --axes --json file (the ratios)")
    ap.add_argument("--trace", help="instead: this step at 220 deg/s against the "
                                    "great-circle optimum (needs casadi)")
    ap.add_argument("--great-circle", type=float, default=0.3,
                    help="with --trace: deg from the great circle the optimum may go "
                         "(default 0.3)")
    ap.add_argument("--law", default="",
                    help="with --trace: the law's variant, NAME=VALUE,... ('' = the defaults)")
    ap.add_argument("--max-iter", type=int, default=150,
                    help="with --trace: IPOPT's iteration limit (default 150)")
    a = ap.parse_args(argv)
    if a.trace is not None:
        if not 0.0 <= a.great_circle < 180.0 or a.max_iter < 1:
            print("--great-circle must be in [0, 180) deg and --max-iter >= 1",
                  file=sys.stderr)
            return 2
        return _trace(a)
    return _variants(a)


if __name__ == "__main__":
    raise SystemExit(main())
