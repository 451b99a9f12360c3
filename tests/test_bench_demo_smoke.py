"""Smoke test of ``tools/bench_demo.py``: the skeleton and the launcher run, every figure is
measured against the skeleton of the same run, with the command and the load recorded.

No timing assertion (the machine is shared): only that the figures exist, are positive and
finite, and that each ratio is the figure over the skeleton's.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_demo_reports_each_figure_against_the_skeleton(tmp_path: Path) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text('name = "short"\nsettle_s = 2.0\nthrust = 0.52\n\n[[event]]\nt = 0.2\n'
                        'arm = true\n\n[[event]]\nt = 0.5\neuler_deg = [20, 0, 0]\n')
    out = subprocess.run(
        [sys.executable, "tools/bench_demo.py", "--rounds", "1", "--exchanges", "300",
         "--no-can-none", "--no-law", "--json", "--launcher-arg=--scenario",
         f"--launcher-arg={scenario}"],
        cwd=ROOT, capture_output=True, text=True, timeout=240, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    doc = json.loads(out.stdout)
    assert doc["errors"] == []
    assert doc["command"].startswith("python tools/bench_demo.py")
    assert doc["loads"] and all(x >= 0 for x in doc["loads"])
    summary = doc["summary"]
    skel = summary["skeleton_factor"]
    assert math.isfinite(skel) and skel > 0
    (sk,) = doc["skeletons"]
    assert sk["exchanges"] == 300 and sk["cpu_s"] > 0
    (demo,) = doc["demos"]
    assert demo["can"] == "auto" and demo["exit_code"] == 0
    assert demo["sim_s"] == pytest.approx(2.5, abs=0.15)  # the short scenario was flown
    assert 0 < demo["steady_sim_s"] <= demo["sim_s"] + 0.05
    assert demo["steady"] > 0 and demo["whole"] > 0
    assert demo["whole"] == pytest.approx(demo["sim_s"] / demo["wall_s"])
    rows = {r["figure"]: r for r in summary["rows"]}
    steady = rows["default demo (--can auto): steady lockstep"]
    assert steady["value"] == pytest.approx(demo["steady"])
    assert steady["vs_skeleton"] == pytest.approx(demo["steady"] / skel)
    assert "default demo (--can auto): whole command" in rows
    assert "vs skeleton" in out.stderr  # the table went to stderr
