#!/usr/bin/env python3
"""Compare two campaigns flown over the same runs (the same seed and sampled fields, e.g. the
two controllers of scenarios/campaigns/iris.toml and iris_px4.toml), run by run.

    .venv/bin/python tools/campaign_compare.py runs/iris runs/iris_px4

Prints, as markdown: the headline metrics of each, the paired pass counts, the settling-time
ratio where both settle, and the pass and settled rates per quintile of every sampled field
(the step axis's yaw content ``|step_axis_z|`` included). Exit status 2 when a directory holds
no results or the two campaigns did not fly the same runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from analysis.campaign import METRICS  # noqa: E402

_NOT_FIELDS = {"run", "point", "controller", "step_axis_x", "step_axis_y", "step_axis_z",
               "step_angle_deg", "pass", "weak_motor", *METRICS}


def _load(d: Path) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    if not (d / "results.parquet").is_file():
        raise OSError(f"no results.parquet in {d} (a finished campaign's --out directory)")
    t = pq.read_table(d / "results.parquet").to_pydict()
    out = {k: np.asarray(v) for k, v in t.items()}
    out["abs_axis_z"] = np.abs(out["step_axis_z"])
    return out


def _quintiles(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = np.quantile(x, [0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    return q, np.clip(np.searchsorted(q, x, side="right") - 1, 0, 4)


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray], na: str, nb: str) -> str:
    lines = [f"| | {na} | {nb} |", "|---|---:|---:|"]

    def row(name: str, f) -> None:  # type: ignore[no-untyped-def]
        lines.append(f"| {name} | {f(a)} | {f(b)} |")

    row("pass", lambda t: f"{100 * t['pass'].astype(bool).mean():.1f} %")
    row("settled", lambda t: f"{100 * t['settled'].astype(bool).mean():.2f} %")
    row("settling p50 / p90 / p99 (s)", lambda t: " / ".join(
        f"{v:.2f}" for v in np.nanpercentile(t["settling_time_s"], [50, 90, 99])))
    row("final error > 10 deg (runs)", lambda t: str(int((t["final_error_deg"] > 10).sum())))
    row("final error p99 (deg)", lambda t: f"{np.percentile(t['final_error_deg'], 99):.2f}")
    row("overshoot p99 (deg)", lambda t: f"{np.percentile(t['overshoot_deg'], 99):.1f}")
    row("great-circle deviation p50 / p99 (deg)", lambda t: " / ".join(
        f"{v:.1f}" for v in np.percentile(t["great_circle_deviation_deg"], [50, 99])))
    pa, pb = a["pass"].astype(bool), b["pass"].astype(bool)
    sa, sb = a["settled"].astype(bool), b["settled"].astype(bool)
    lines += ["", f"Paired: both pass {int((pa & pb).sum())}, only {na} {int((pa & ~pb).sum())}, "
              f"only {nb} {int((~pa & pb).sum())}, neither {int((~pa & ~pb).sum())}."]
    both = sa & sb
    if both.any():
        r = a["settling_time_s"][both] / b["settling_time_s"][both]
        lines.append(f"Where both settle ({int(both.sum())} runs): {na}/{nb} settling time "
                     f"p50 {np.median(r):.2f}, p90 {np.percentile(r, 90):.2f}; {na} slower on "
                     f"{int((r > 1).sum())}.")
    tu = a["final_error_deg"] > 10
    if tu.any():
        lines.append(f"Of the {int(tu.sum())} runs {na} ends more than 10 deg off, {nb} settles "
                     f"{int(sb[tu].sum())}.")
    fields = [k for k in a if k not in _NOT_FIELDS and a[k].dtype.kind == "f"
              and np.ptp(a[k]) > 0]
    lines += ["", f"| field (quintiles) | range | {na} pass | {nb} pass | {na} settled | "
              f"{nb} settled |", "|---|---|---|---|---|---|"]
    for f in sorted(fields):
        q, bins = _quintiles(a[f])

        def rates(m: np.ndarray, bins: np.ndarray = bins) -> str:
            return " ".join(f"{100 * m[bins == i].mean():.1f}" for i in range(5))

        lines.append(f"| {f} | {q[0]:.3g} .. {q[-1]:.3g} | {rates(pa)} | {rates(pb)} | "
                     f"{rates(sa)} | {rates(sb)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", type=Path, help="a campaign's output directory")
    ap.add_argument("b", type=Path, help="another, over the same runs")
    args = ap.parse_args(argv)
    try:
        a, b = _load(args.a), _load(args.b)
    except (OSError, ImportError) as e:
        print(f"campaign_compare: {e}", file=sys.stderr)
        return 2
    if not (np.array_equal(a["run"], b["run"]) and np.array_equal(a["point"], b["point"])
            and all(np.array_equal(a[k], b[k]) for k in a if k in b
                    and k not in _NOT_FIELDS and a[k].dtype.kind == "f")):
        print("campaign_compare: the two campaigns did not fly the same runs (seed, fields)",
              file=sys.stderr)
        return 2
    na = str(a["controller"][0]) if len(a["controller"]) else str(args.a)
    nb = str(b["controller"][0]) if len(b["controller"]) else str(args.b)
    if na == nb:
        na, nb = args.a.name, args.b.name
    print(compare(a, b, na, nb))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
