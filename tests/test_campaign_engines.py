"""The campaign engines on real processes: the local pool and a real Dask LocalCluster (2 worker
processes). The same table as one in-process flight, whatever the engine and chunking; a worker
killed mid-chunk costs only that chunk; a killed campaign resumes; bad specs are refused.
(Ray: tests/test_campaign_ray.py.)"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from analysis.campaign import SpecError, fly_chunk, parse_spec, table_columns
from analysis.campaign_engine import read_results, run_campaign

ROOT = Path(__file__).resolve().parent.parent
pytest.importorskip("pyarrow")

SPEC_TOML = """
[campaign]
runs = 12
seed = 5
duration_s = {duration}
controller = "{controller}"
kernel = "numpy"
pass_settling_s = 0.4
[vehicle]
base = "iris"
inertia_scale = {{ dist = "uniform", low = 0.7, high = 1.3 }}
tau_scale = {{ dist = "loguniform", low = 0.5, high = 2.0 }}
weak_motor = "random"
weak_motor_scale = {{ dist = "uniform", low = 0.85, high = 1.0 }}
[disturbance]
gyro_noise_std_dps = 0.3
[step]
angle_deg = {{ dist = "uniform", low = 10, high = 120 }}
[params]
ATT_RATE_MAX = [360, 720]
"""


def _spec_file(tmp: Path, duration: float = 0.3, controller: str = "slerp") -> Path:
    p = tmp / f"spec-{controller}.toml"
    p.write_text(SPEC_TOML.format(duration=duration, controller=controller))
    return p


def _reference(path: Path) -> dict[str, np.ndarray]:
    """The whole campaign flown in this process in one chunk."""
    from analysis.campaign import load_spec

    spec = load_spec(path)
    cols = fly_chunk(spec, 0, spec.runs)
    return {c: cols[c] for c in table_columns(spec)}


def assert_same_table(got: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> None:
    assert list(got) == list(ref)
    for k, v in ref.items():
        if v.dtype == object:
            assert [str(x) for x in got[k]] == list(v), k
        else:
            assert np.array_equal(np.asarray(got[k], dtype=v.dtype), v, equal_nan=True), k


@pytest.fixture(scope="module")
def spec_and_ref(tmp_path_factory):
    d = tmp_path_factory.mktemp("spec")
    p = _spec_file(d)
    return p, _reference(p)


def test_local_engine_retries_a_killed_worker_and_matches(spec_and_ref, tmp_path):
    path, ref = spec_and_ref
    from analysis.campaign import load_spec

    marker = tmp_path / "killed"
    res = run_campaign(load_spec(path), tmp_path / "out", engine="local", workers=2,
                       chunk_runs=5, kill_once=(str(marker), 1), report=False)
    assert marker.exists()  # a worker really died with chunk 1 in hand
    assert res.retried >= 1 and res.chunks == 3 and res.skipped == 0
    assert_same_table(read_results(res.results), ref)


def test_killed_campaign_resumes_skipping_finished_chunks(tmp_path):
    path = _spec_file(tmp_path, duration=0.4)
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "tools" / "campaign.py"), str(path), "--out", str(out),
           "--workers", "1", "--chunk-runs", "1", "--quiet", "--no-report"]
    proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    chunks = out / "chunks"
    deadline = time.monotonic() + 120.0
    try:
        while time.monotonic() < deadline:
            if chunks.exists() and len(list(chunks.glob("part-*.parquet"))) >= 2:
                break
            if proc.poll() is not None:
                pytest.fail(f"campaign ended early: {proc.stderr.read().decode()}")
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its worker, mid-campaign
        proc.wait()
    kept = {p.name: p.stat().st_mtime_ns for p in chunks.glob("part-*.parquet")}
    assert 2 <= len(kept) < 12
    assert not (out / "results.parquet").exists()
    assert not list(chunks.glob("*.tmp"))  # nothing half-written under a final name
    from analysis.campaign import load_spec

    res = run_campaign(load_spec(path), out, engine="local", workers=2, report=False)
    assert res.skipped == len(kept) and res.chunks == 12 and res.chunk_runs == 1
    for name, mtime in kept.items():  # the finished chunks were not flown again
        assert (chunks / name).stat().st_mtime_ns == mtime
    assert_same_table(read_results(res.results), _reference(path))
    # another spec into the same directory is refused, naming the directory
    other = parse_spec({**load_spec(path).raw, "campaign": {**load_spec(path).raw["campaign"],
                                                            "seed": 6}})
    with pytest.raises(SpecError, match="holds another campaign"):
        run_campaign(other, out, engine="local", workers=1, report=False)


def test_cli_refuses_a_bad_spec_with_a_clear_message(tmp_path):
    p = tmp_path / "bad.toml"
    spec = SPEC_TOML.format(duration=0.3, controller="slerp")
    p.write_text(spec.replace("tau_scale", "tau_scal"))
    for engine in ("local", "dask"):
        r = subprocess.run([sys.executable, str(ROOT / "tools" / "campaign.py"), str(p),
                            "--engine", engine, "--out", str(tmp_path / "o")], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2
        assert "[vehicle] tau_scal: unknown key" in r.stderr
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_dask_local_cluster_same_table_after_a_killed_worker(spec_and_ref, tmp_path):
    pytest.importorskip("distributed")
    path, ref = spec_and_ref
    from analysis.campaign import load_spec

    marker = tmp_path / "killed"
    res = run_campaign(load_spec(path), tmp_path / "out", engine="dask", workers=2,
                       chunk_runs=4, kill_once=(str(marker), 0), report=True)
    assert marker.exists()  # the worker that took chunk 0 died; the scheduler reran it
    assert res.chunks == 3
    assert_same_table(read_results(res.results), ref)
    assert res.report is not None and "Settling-time CDF" in res.report.read_text()


def test_px4_campaign_same_table_on_local_and_dask(spec_and_ref, tmp_path):
    """``controller = "px4"`` (the vectorised PX4 chain) on the local pool and on a Dask
    LocalCluster: the in-process table, which is not the SLERP law's."""
    from analysis.campaign import load_spec

    path = _spec_file(tmp_path, controller="px4")
    ref = _reference(path)
    assert set(ref["controller"]) == {"px4"}
    slerp = spec_and_ref[1]  # the same spec flown by the SLERP law
    assert not np.array_equal(ref["overshoot_deg"], slerp["overshoot_deg"])
    assert np.array_equal(ref["angle_deg"], slerp["angle_deg"])  # the same airframes and steps
    res = run_campaign(load_spec(path), tmp_path / "local", engine="local", workers=2,
                       chunk_runs=5, report=False)
    assert_same_table(read_results(res.results), ref)
    pytest.importorskip("distributed")
    res = run_campaign(load_spec(path), tmp_path / "dask", engine="dask", workers=2,
                       chunk_runs=4, report=False)
    assert_same_table(read_results(res.results), ref)


def test_map_tasks_keeps_order_and_names_bad_engines():
    import math

    from analysis.campaign_engine import EngineError, map_tasks

    xs = [float(i * i) for i in range(7)]
    assert map_tasks(math.sqrt, xs, engine="local", workers=2) == [float(i) for i in range(7)]
    with pytest.raises(EngineError, match="unknown engine 'spark'"):
        map_tasks(math.sqrt, xs, engine="spark")
