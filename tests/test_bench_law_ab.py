"""tools/bench_law_ab.py: the law of another checkout against this one (no timing assertion)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tools import bench_law_ab

ROOT = Path(__file__).resolve().parents[1]


def _copy_law(dst: Path) -> Path:
    src = ROOT / "fc" / "control"
    (dst / "fc" / "control").mkdir(parents=True)
    for name in ("slerp.py", "mixer.py"):
        shutil.copy(src / name, dst / "fc" / "control" / name)
    return dst / "fc" / "control"


def test_same_law_is_identical(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _copy_law(tmp_path)
    assert bench_law_ab.main(["--before", str(tmp_path), "--rounds", "1", "--steps", "200"]) == 0
    out = capsys.readouterr().out
    assert "identical: 4000 steps" in out and "paired ratios" in out


def test_a_changed_result_is_caught(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    law = _copy_law(tmp_path) / "slerp.py"
    text = law.read_text()
    assert text.count("phi = 2.0 * _atan2(s, dw)") == 1
    law.write_text(text.replace("phi = 2.0 * _atan2(s, dw)",
                                "phi = 2.0 * _atan2(s, dw) * (1 + 1e-15)"))
    assert bench_law_ab.main(["--before", str(tmp_path), "--rounds", "1", "--steps", "200"]) == 1
    assert "results differ at step" in capsys.readouterr().err


def test_a_checkout_without_the_law_is_refused(tmp_path: Path) -> None:
    assert bench_law_ab.main(["--before", str(tmp_path)]) == 2
