"""A campaign's summary (JSON-ready) and its HTML report with plots (matplotlib, Agg).

The report is for a control engineer: the pass rate and the settling-time distribution per
grid point (a CDF: the fraction of runs settled by each time; runs that never settle keep it
below 1), the worst runs with their airframes, the pass rate across the range of each sampled
field (which airframes fail), and every metric against every sampled field.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from analysis.campaign import METRICS, CampaignSpec

__all__ = ["summarize", "write_report"]

Cols = Mapping[str, np.ndarray]
_PLOTTED = ("settling_time_s", "overshoot_deg", "great_circle_deviation_deg", "peak_rate_dps",
            "final_error_deg")


def _label(spec: CampaignSpec, k: int) -> str:
    g = spec.grid[k]
    parts = [f"{key}={g[key]:g}" for key in spec.grid_keys]
    return f"{spec.controller} " + (", ".join(parts) if parts else "(one point)")


def _pct(x: np.ndarray, q: float) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if len(x) else None


def _fields(spec: CampaignSpec, cols: Cols) -> list[str]:
    f = [c for c in spec.sampled_fields if c in cols]
    if "weak_motor" in cols:
        f.append("weak_motor")
    return f


def summarize(spec: CampaignSpec, cols: Cols, run_info: Mapping[str, Any]) -> dict[str, Any]:
    """Counts, pass rates and metric percentiles per grid point, the worst runs, and the pass
    rate per quintile of each sampled field."""
    pts = cols["point"]
    out: dict[str, Any] = {
        "name": spec.name, "runs": spec.runs, "points": spec.points, "rows": int(len(pts)),
        "controller": spec.controller, "duration_s": spec.duration_s,
        "pass_settling_s": spec.pass_settling_s, "run": dict(run_info),
        "pass_rate": float(np.mean(cols["pass"])) if len(pts) else None, "by_point": [],
    }
    for k in range(spec.points):
        sel = pts == k
        st = cols["settling_time_s"][sel]
        d: dict[str, Any] = {
            "point": k, "label": _label(spec, k), "params": dict(spec.grid[k]),
            "rows": int(sel.sum()), "pass_rate": float(np.mean(cols["pass"][sel])),
            "settled_rate": float(np.mean(cols["settled"][sel])),
        }
        for q in (50, 90, 99):
            d[f"settling_p{q}_s"] = _pct(st, q)
        d["settling_max_s"] = _pct(st, 100)
        for m in ("overshoot_deg", "great_circle_deviation_deg", "peak_rate_dps",
                  "final_error_deg"):
            d[f"{m}_p99"] = _pct(cols[m][sel], 99)
            d[f"{m}_max"] = _pct(cols[m][sel], 100)
        out["by_point"].append(d)
    out["worst"] = _worst(spec, cols, 10)
    out["pass_by_field"] = _by_field(spec, cols)
    return out


def _worst(spec: CampaignSpec, cols: Cols, n: int) -> list[dict[str, Any]]:
    """Failed runs first (largest final error), then the slowest to settle."""
    st = np.nan_to_num(cols["settling_time_s"], nan=np.inf)
    key = np.where(cols["pass"], st, np.inf)
    order = np.lexsort((-cols["final_error_deg"], -key))[:n]
    rows = []
    for i in order:
        r: dict[str, Any] = {"run": int(cols["run"][i]), "point": int(cols["point"][i]),
                             "pass": bool(cols["pass"][i])}
        for f in _fields(spec, cols):
            r[f] = float(cols[f][i])
        for m in METRICS:
            v = cols[m][i]
            r[m] = bool(v) if m == "settled" else (None if not np.isfinite(v) else float(v))
        rows.append(r)
    return rows


def _by_field(spec: CampaignSpec, cols: Cols) -> dict[str, Any]:
    """Pass rate in each quintile of each sampled field (all points together)."""
    res: dict[str, Any] = {}
    ok = cols["pass"].astype(bool)
    for f in _fields(spec, cols):
        x = cols[f].astype(np.float64)
        if f == "weak_motor":
            bins = [(float(v), float(v)) for v in np.unique(x)]
            rates = [float(np.mean(ok[x == v])) for v, _ in bins]
        else:
            edges = np.quantile(x, np.linspace(0.0, 1.0, 6))
            idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 4)
            bins = [(float(edges[i]), float(edges[i + 1])) for i in range(5)]
            rates = [float(np.mean(ok[idx == i])) if np.any(idx == i) else math.nan
                     for i in range(5)]
        res[f] = {"bins": bins, "pass_rate": rates,
                  "spread": float(np.nanmax(rates) - np.nanmin(rates)) if rates else 0.0}
    return res


# ------------------------------------------------------------------------------- html


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "<img src='data:image/png;base64," + base64.b64encode(buf.getvalue()).decode() + "'>"


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.4g}"
    return html.escape(str(v))


def _table(rows: list[dict[str, Any]], keys: list[str]) -> str:
    head = "".join(f"<th>{html.escape(k)}</th>" for k in keys)
    body = "".join(
        "<tr>" + "".join(f"<td>{_fmt(r.get(k))}</td>" for k in keys) + "</tr>" for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def write_report(spec: CampaignSpec, cols: Cols, summary: Mapping[str, Any]) -> str:
    """The report as one self-contained HTML page (plots inline as PNG)."""
    plt: Any
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        plt = None
    ri = summary["run"]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>",
        html.escape(spec.name), "</title><style>body{font-family:sans-serif;margin:2em}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px;"
        "text-align:right}</style></head><body>",
        f"<h1>Campaign {html.escape(spec.name)}</h1>",
        f"<p>{spec.runs} runs x {spec.points} grid point(s) = {summary['rows']} rows; "
        f"{html.escape(spec.controller)} law on sampled <b>{html.escape(spec.base)}</b> airframes; "
        f"{spec.duration_s:g} s per step; pass = settled within 2 deg by "
        f"{spec.pass_settling_s:g} s. Engine {html.escape(str(ri.get('engine')))}, "
        f"{ri.get('workers')} worker(s), kernel {html.escape(str(ri.get('kernel')))}, "
        f"{ri.get('chunks')} chunks ({ri.get('chunks_skipped')} resumed from disk, "
        f"{ri.get('chunks_retried')} retried), {_fmt(ri.get('wall_s'))} s wall, "
        f"{_fmt(ri.get('vehicle_control_steps_per_s'))} vehicle-control-steps/s.</p>",
        "<h2>Pass rate and settling time per grid point</h2>",
        _table(list(summary["by_point"]), ["label", "rows", "pass_rate", "settled_rate",
                                           "settling_p50_s", "settling_p90_s",
                                           "settling_p99_s", "settling_max_s",
                                           "overshoot_deg_p99", "final_error_deg_max"]),
    ]
    if plt is not None:
        fig, ax = plt.subplots(figsize=(7, 4))
        for k in range(spec.points):
            st = np.sort(cols["settling_time_s"][cols["point"] == k])
            n = max(1, int(np.sum(cols["point"] == k)))
            st = st[np.isfinite(st)]
            ax.step(np.concatenate([[0.0], st]), np.arange(len(st) + 1) / n, where="post",
                    label=_label(spec, k))
        ax.axvline(spec.pass_settling_s, color="k", lw=0.8, ls="--")
        ax.set_xlabel("settling time to 2 deg, s")
        ax.set_ylabel("fraction of runs settled")
        ax.set_ylim(0, 1.01)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        parts += ["<h3>Settling-time CDF</h3>", _png(fig)]
    fields = _fields(spec, cols)
    worst = list(summary["worst"])
    parts += ["<h2>Worst runs</h2>",
              _table(worst, ["run", "point", "pass", *fields, *METRICS])]
    pbf = summary["pass_by_field"]
    rows = []
    for f, d in sorted(pbf.items(), key=lambda kv: -kv[1]["spread"]):
        r: dict[str, Any] = {"field": f, "spread": d["spread"]}
        for i, ((lo, hi), pr) in enumerate(zip(d["bins"], d["pass_rate"], strict=True)):
            r[f"bin{i + 1}"] = f"{lo:.3g}..{hi:.3g}: {pr:.3f}"
        rows.append(r)
    nb = max((len(d["bins"]) for d in pbf.values()), default=0)
    parts += ["<h2>Which airframes fail: pass rate per quintile of each sampled field</h2>",
              "<p>Sorted by the spread between the best and the worst bin.</p>",
              _table(rows, ["field", "spread", *[f"bin{i + 1}" for i in range(nb)]])]
    if plt is not None and fields:
        # at most 20,000 points per panel (every k-th row: deterministic), failures all kept
        ok_all = cols["pass"].astype(bool)
        stride = max(1, len(ok_all) // 20_000)
        keep = (np.arange(len(ok_all)) % stride == 0) | ~ok_all
        cols = {c: v[keep] for c, v in cols.items()}
        ok = ok_all[keep]
        parts.append("<h2>Each metric against each sampled field</h2>")
        for m in _PLOTTED:
            fig, axs = plt.subplots(1, len(fields), figsize=(2.2 * len(fields), 2.2),
                                    squeeze=False, sharey=True)
            y = cols[m].astype(np.float64)
            if m == "settling_time_s":
                y = np.where(np.isfinite(y), y, spec.duration_s)
            for a, f in zip(axs[0], fields, strict=True):
                x = cols[f].astype(np.float64)
                a.scatter(x[ok], y[ok], s=2, alpha=0.3, color="tab:blue", lw=0)
                a.scatter(x[~ok], y[~ok], s=4, alpha=0.6, color="tab:red", lw=0)
                a.set_xlabel(f, fontsize=7)
                a.tick_params(labelsize=6)
            axs[0][0].set_ylabel(m, fontsize=7)
            parts += [f"<h3>{html.escape(m)}</h3>",
                      "<p>blue: pass, red: fail (not settled runs at the window's end)</p>"
                      if m == "settling_time_s" else "", _png(fig)]
    parts.append("</body></html>")
    return "".join(parts)
