"""A short soak (tools/soak.py): lockstep flight with a random target every simulated second.

Real processes. Asserted by the tool and checked here: no crash, RSS flat after the warm-up, no
tlog record lost (every packet the FC decoded and sent is in its tlog, counted against its own
counters, the simulator's tlog and the ground station's count), one period per applied command.
The 10-minute run's figures are in docs/RELIABILITY.md.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.reliability_util import record

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_short_soak(tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "soak.py"), "--duration", "60", "--warmup", "20",
         "--seed", "3", "--out", str(tmp_path), "--json"],
        capture_output=True, text=True, timeout=180, env=env, cwd=str(ROOT),
    )
    out = json.loads(res.stdout)
    record("soak_short", out)
    failed = [k for k, ok in out["checks"].items() if not ok]
    assert res.returncode == 0 and out["ok"], (failed, out["problems"], res.stderr[-2000:])
    c = out["counts"]
    assert c["fc_tlog_from_sim"] == c["fc_decoded_from_sim"] > 0
    assert c["fc_tlog_sent"] == c["sim_tlog_from_fc"] + c["gcs_received"]
    # 60 s at 500 Hz, plus the period the scenario ends on
    assert c["sim_periods"] == c["sim_commands_applied"] == 30001
