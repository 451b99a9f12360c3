"""Compare the SLERP law with the PX4-style cascade against the time-optimal bound.

Flies steps of 10..180 deg about roll, pitch, yaw, random axes and combined tilt+yaw on both
shipped vehicles, in-process (controller + mixer at 500 Hz, the simulator's RK4 dynamics at
1 kHz on the test stand, motor lag, collective at hover), for both laws at two body-rate
settings ("free": 2000 deg/s, the torque is the limit; "220": PX4's 220/220/200 deg/s), plus
the robustness cases of :data:`analysis.stepsim.CASES` (same seeds for both laws). Writes the
tables and plots into docs/CONTROL.md (between the GENERATED markers) and docs/img/.

    .venv/bin/python tools/compare_controllers.py --jobs 2
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from analysis.stepsim import (  # noqa: E402
    CASES,
    Case,
    StepJob,
    StepResult,
    fly_batch,
    params_for_vehicle,  # noqa: E402
)
from geometry import quaternion as qm  # noqa: E402
from geometry.quaternion import Quat  # noqa: E402
from sitl.vehicle import load_vehicle  # noqa: E402

DEG = math.pi / 180.0
ANGLES = (10, 30, 60, 90, 135, 180)
CATEGORIES = ("roll", "pitch", "yaw", "random", "combined")
VEHICLES = ("iris", "racer")
LAWS = {0: "SLERP", 1: "PX4"}
SETTINGS = {  # name: (overrides, bound rate limit rad/s)
    "free": (
        {"ATT_RATE_MAX": 2000.0, "MC_ROLLRATE_MAX": 1800.0, "MC_PITCHRATE_MAX": 1800.0,
         "MC_YAWRATE_MAX": 1800.0},
        math.inf,
    ),
    "220": ({"ATT_RATE_MAX": 220.0}, 220.0 * DEG),
}
DURATION = 4.0
ROBUST_STEPS = (("roll", 30), ("roll", 90), ("roll", 180), ("pitch", 90), ("yaw", 90),
                ("random", 90), ("combined", 90))
BEGIN, END = "<!-- BEGIN GENERATED -->", "<!-- END GENERATED -->"


def goal_for(category: str, angle_deg: float) -> Quat:
    """The goal attitude (start: level, heading north) of a step."""
    a = angle_deg * DEG
    if category == "roll":
        return qm.from_axis_angle((1, 0, 0), a)
    if category == "pitch":
        return qm.from_axis_angle((0, 1, 0), a)
    if category == "yaw":
        return qm.from_axis_angle((0, 0, 1), a)
    if category == "random":
        rng = np.random.default_rng(int(angle_deg) + 1000)
        return qm.from_axis_angle(tuple(float(c) for c in rng.normal(size=3)), a)
    # combined: tilt and yaw of about equal share, eigen-angle = angle (axis 45 deg up)
    rng = np.random.default_rng(int(angle_deg) + 2000)
    az = float(rng.uniform(0, 2 * math.pi))
    axis = (math.cos(az), math.sin(az), 1.0)
    return qm.from_axis_angle(axis, a)


@dataclass(frozen=True)
class Row:
    vehicle: str
    law: str
    setting: str
    case: str
    category: str
    angle: int
    result: StepResult


def _run_chunk(specs: list[tuple[str, int, str, str, str, int]]) -> list[Row]:
    jobs = []
    for veh, ctl, setting, case_name, cat, ang in specs:
        v = load_vehicle(veh)
        case = next((c for c in CASES if c.name == case_name), Case())
        ov, rate = SETTINGS[setting]
        p = params_for_vehicle(v, case=case, overrides={**ov, "ATT_CONTROLLER": ctl})
        jobs.append(StepJob(v, p, qm.IDENTITY, goal_for(cat, ang), case, seed=ang + 17,
                            bound_rate_max=rate))
    res = fly_batch(jobs, DURATION)
    return [Row(s[0], LAWS[s[1]], s[2], s[3], s[4], s[5], r)
            for s, r in zip(specs, res, strict=True)]


def run_all(n_jobs: int) -> list[Row]:
    specs: list[tuple[str, int, str, str, str, int]] = []
    for veh in VEHICLES:
        for ctl in LAWS:
            for setting in SETTINGS:
                for cat in CATEGORIES:
                    for ang in ANGLES:
                        specs.append((veh, ctl, setting, "nominal", cat, ang))
                for case in CASES:
                    if setting == "free" and ctl == 1:
                        continue  # the baseline's robustness is flown at its own defaults
                    for cat, ang in ROBUST_STEPS:
                        specs.append((veh, ctl, setting, case.name, cat, ang))
    chunks = [specs[i::max(1, n_jobs * 4)] for i in range(max(1, n_jobs * 4))]
    rows: list[Row] = []
    with ProcessPoolExecutor(max_workers=n_jobs) as ex:
        for part in ex.map(_run_chunk, chunks):
            rows += part
    return rows


def _f(x: float, nd: int = 2) -> str:
    return "never" if not math.isfinite(x) else f"{x:.{nd}f}"


def step_table(rows: list[Row], vehicle: str, setting: str) -> str:
    sel = {(r.law, r.category, r.angle): r for r in rows
           if r.vehicle == vehicle and r.setting == setting and r.case == "nominal"}
    out = [
        "| step | deg | bound band s | SLERP settle s | ratio | overshoot % | gc dev deg "
        "| peak dps | sat s | PX4 settle s | ratio | overshoot % | gc dev deg | peak dps "
        "| sat s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for cat in CATEGORIES:
        for ang in ANGLES:
            s, p = sel[("SLERP", cat, ang)].result, sel[("PX4", cat, ang)].result
            cells = [cat, f"{s.metrics.step_deg:.0f}", f"{s.bound.band_s:.3f}"]
            for r in (s, p):
                m = r.metrics
                cells += [_f(r.settling_s, 3), _f(r.ratio), f"{100 * r.overshoot_frac:.1f}",
                          f"{m.max_great_circle_deviation_deg:.2f}", f"{m.peak_rate_dps:.0f}",
                          f"{m.saturation_time_s or 0.0:.3f}"]
            out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def summary_table(rows: list[Row]) -> str:
    """Worst settling ratio per category (and worst overshoot, gc deviation)."""
    out = ["| vehicle | setting | law | " + " | ".join(
        f"{c} 10 / 30-180" for c in CATEGORIES) + " | max overshoot % | max gc dev deg |",
           "|---|---|---|" + "---:|" * (len(CATEGORIES) + 2)]
    for veh in VEHICLES:
        for setting in SETTINGS:
            for law in LAWS.values():
                sel = [r for r in rows if r.vehicle == veh and r.setting == setting
                       and r.law == law and r.case == "nominal"]
                cells = [veh, setting, law]
                for cat in CATEGORIES:
                    small = max(r.result.ratio for r in sel if r.category == cat and r.angle == 10)
                    big = max(r.result.ratio for r in sel if r.category == cat and r.angle > 10)
                    cells.append(f"{_f(small)} / {_f(big)}")
                cells.append(f"{max(100 * r.result.overshoot_frac for r in sel):.1f}")
                cells.append(
                    f"{max(r.result.metrics.max_great_circle_deviation_deg for r in sel):.2f}")
                out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def speedup_table(rows: list[Row], vehicle: str) -> str:
    sel = {(r.law, r.category, r.angle): r.result for r in rows
           if r.vehicle == vehicle and r.setting == "220" and r.case == "nominal"}
    out = ["| step | " + " | ".join(str(a) for a in ANGLES) + " |",
           "|---|" + "---:|" * len(ANGLES)]
    for cat in CATEGORIES:
        cells = [cat]
        for ang in ANGLES:
            s, p = sel[("SLERP", cat, ang)], sel[("PX4", cat, ang)]
            if not math.isfinite(p.settling_s):
                cells.append("PX4 never")
            else:
                cells.append(f"{100 * (1 - s.settling_s / p.settling_s):.0f}%")
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def robust_table(rows: list[Row], vehicle: str) -> str:
    out = ["| case | law, rate setting | settled (all steps) | worst ratio | worst overshoot % "
           "| worst gc dev deg | worst final error deg |",
           "|---|---|---|---:|---:|---:|---:|"]
    for case in CASES:
        for law, setting in (("SLERP", "free"), ("SLERP", "220"), ("PX4", "220")):
            sel = [r.result for r in rows if r.vehicle == vehicle and r.case == case.name
                   and r.law == law and r.setting == setting]
            settled = all(math.isfinite(r.settling_s) for r in sel)
            out.append(
                f"| {case.name} | {law}, {setting} | {'yes' if settled else 'NO'} | "
                f"{_f(max(r.ratio for r in sel))} | "
                f"{max(100 * r.overshoot_frac for r in sel):.1f} | "
                f"{max(r.metrics.max_great_circle_deviation_deg for r in sel):.2f} | "
                f"{max(r.metrics.final_error_deg for r in sel):.3f} |")
    return "\n".join(out)


def plots(rows: list[Row], img: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img.mkdir(parents=True, exist_ok=True)
    names = []
    for veh in VEHICLES:
        fig, axes = plt.subplots(1, len(CATEGORIES), figsize=(16, 3.6), sharey=True)
        for ax, cat in zip(axes, CATEGORIES, strict=True):
            for law, setting, style in (("SLERP", "free", "o-"), ("SLERP", "220", "s--"),
                                        ("PX4", "220", "^-"), ("PX4", "free", "v:")):
                sel = sorted((r for r in rows if r.vehicle == veh and r.law == law
                              and r.setting == setting and r.case == "nominal"
                              and r.category == cat), key=lambda r: r.angle)
                ys = [min(r.result.ratio, 8.0) for r in sel]
                ax.plot([r.angle for r in sel], ys, style, label=f"{law} {setting}")
            ax.axhline(1.0, color="k", lw=0.8)
            ax.set_title(cat)
            ax.set_xlabel("step, deg")
            ax.set_ylim(0.8, 8.2)
            ax.set_yscale("log")
        axes[0].set_ylabel("settling to 2 deg / bound (capped at 8)")
        axes[-1].legend(fontsize=8)
        fig.suptitle(f"{veh}: settling time over the time-optimal band time")
        fig.tight_layout()
        name = f"ratio_{veh}.png"
        fig.savefig(img / name, dpi=90)
        plt.close(fig)
        names.append(name)
    # time responses on the Iris
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    for ax, (cat, ang) in zip(axes, (("roll", 90), ("yaw", 90), ("combined", 135)),
                              strict=True):
        for law, setting, style in (("SLERP", "free", "-"), ("SLERP", "220", "--"),
                                    ("PX4", "220", "-.")):
            r = next(r.result for r in rows if r.vehicle == "iris" and r.law == law
                     and r.setting == setting and r.case == "nominal" and r.category == cat
                     and r.angle == ang)
            ax.plot(r.t, r.angle_deg, style, label=f"{law} {setting}")
        b = r.bound
        ax.axvline(b.bang_bang_band_s, color="k", lw=0.8, label="bound (no rate limit)")
        ax.axvline(b.rate_limited_band_s if b.rate_limit_binds else b.bang_bang_band_s,
                   color="gray", lw=0.8, ls=":", label="bound (220 deg/s)")
        ax.axhline(2.0, color="k", lw=0.5, ls=":")
        ax.set_xlim(0, 2.0)
        ax.set_title(f"iris {cat} {ang} deg")
        ax.set_xlabel("t, s")
        ax.set_ylabel("angle to goal, deg")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(img / "response_iris.png", dpi=90)
    plt.close(fig)
    names.append("response_iris.png")
    # robustness overshoot
    fig, ax = plt.subplots(figsize=(10, 3.6))
    labels = [c.name for c in CASES]
    x = np.arange(len(labels))
    for k, (law, setting) in enumerate((("SLERP", "free"), ("SLERP", "220"), ("PX4", "220"))):
        ys = [max(100 * r.result.overshoot_frac for r in rows if r.vehicle == "iris"
                  and r.case == c and r.law == law and r.setting == setting) for c in labels]
        ax.bar(x + (k - 1) * 0.27, ys, 0.27, label=f"{law} {setting}")
    ax.axhline(10.0, color="k", lw=0.8)
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel("worst overshoot, % of step")
    ax.set_title("iris robustness cases (line: the 10 % target)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(img / "robust_iris.png", dpi=90)
    plt.close(fig)
    names.append("robust_iris.png")
    return names


def render(rows: list[Row], command: str, images: list[str]) -> str:
    parts = [
        f"Produced by `{command}` (simulated time only; deterministic for the seeds in the "
        "tool).",
        "",
        "### Worst settling ratio per category (nominal)",
        "",
        "Ratio = settling time to 2 deg / time-optimal band time (the rate-limited one when the "
        "setting's limit binds). Columns: 10-deg step / worst of 30..180 deg.",
        "",
        summary_table(rows),
        "",
        "![settling ratios, iris](img/ratio_iris.png)",
        "",
        "![settling ratios, racer](img/ratio_racer.png)",
        "",
        "![responses](img/response_iris.png)",
        "",
        "### SLERP faster than PX4 at 220 deg/s (1 - t_SLERP / t_PX4)",
        "",
    ]
    for veh in VEHICLES:
        parts += [f"**{veh}**", "", speedup_table(rows, veh), ""]
    parts += ["### Robustness (steps: " + ", ".join(f"{c} {a}" for c, a in ROBUST_STEPS)
              + ")", "", "![robustness](img/robust_iris.png)", ""]
    for veh in VEHICLES:
        parts += [f"**{veh}**", "", robust_table(rows, veh), ""]
    parts += ["### Every step", ""]
    for veh in VEHICLES:
        for setting in SETTINGS:
            parts += [f"**{veh}, rate setting {setting}**", "", step_table(rows, veh, setting),
                      ""]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "CONTROL.md")
    args = ap.parse_args(argv)
    rows = run_all(args.jobs)
    images = plots(rows, args.doc.parent / "img")
    command = "python tools/compare_controllers.py " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    body = render(rows, command.strip(), images)
    text = args.doc.read_text() if args.doc.exists() else f"# Control quality\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        text += f"\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    args.doc.write_text(f"{head}{BEGIN}\n{body}\n{END}{tail}")
    print(summary_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
