"""Smoke test of the benchmark suite: ``tools/bench.py --quick --json`` yields every figure.

No timing assertion: only that each figure was measured, with its baseline of the same run, a
consistent ratio, and the machine and command recorded.
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _suite_module() -> Any:
    spec = importlib.util.spec_from_file_location("tools_bench", ROOT / "tools" / "bench.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("tools_bench", module)  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def report() -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, "tools/bench.py", "--quick", "--json"], cwd=ROOT, capture_output=True,
        text=True, timeout=300, check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    doc: dict[str, Any] = json.loads(out.stdout)
    doc["_table"] = out.stderr
    return doc


@pytest.mark.slow
def test_every_figure_is_measured_against_its_baseline(report: dict[str, Any]) -> None:
    keys = _suite_module().FIGURE_KEYS
    figures = report["figures"]
    assert set(keys) <= set(figures), set(keys) - set(figures)
    for key in keys:
        f = figures[key]
        assert f["error"] == "", (key, f["error"])
        for name in ("value", "baseline_value", "ratio"):
            assert math.isfinite(f[name]) and f[name] > 0, (key, name, f[name])
        assert f["ratio"] == pytest.approx(f["value"] / f["baseline_value"], rel=1e-9), key
        assert f["baseline"] and f["unit"], key
        assert f["what"] in report["_table"], key  # the table shows the row too


@pytest.mark.slow
def test_machine_command_and_specific_checks(report: dict[str, Any]) -> None:
    assert report["quick"] is True
    assert report["command"].startswith("python tools/bench.py") and "--quick" in report["command"]
    for field in ("cpu", "cores", "python", "numpy"):
        assert report["machine"][field], field
    figures = report["figures"]
    # RotorPy is optional: either it is the baseline, or the row says why it is not
    phys = figures["physics_single"]
    assert "RotorPy" in phys["baseline"]
    if report["machine"].get("rotorpy") == "not installed":
        assert "RotorPy not installed" in phys["note"]
    else:
        assert phys["baseline"].startswith("RotorPy Multirotor.step")
    # the slerp figure only counts when the values agree with scipy to 1e-12
    assert figures["slerp_batch"]["extra"]["agree"] is True
    assert figures["slerp_batch"]["extra"]["max_rotation_difference"] <= 1e-12
    assert figures["tlog_read"]["extra"]["agree"] is True
    # the lockstep runs flew the whole scenario and both processes exited cleanly
    for run in figures["lockstep_rtf_cpu"]["extra"]["runs"]:
        assert run["fc_exit"] == 0 and run["sim_exit"] == 0
        assert run["sim_s"] > 20.0  # scenarios/default.toml is 23 s of simulated time
