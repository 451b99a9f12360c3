"""The campaign engine on a real local Ray (2 CPUs, started once for the module: Ray's start-up
is slow): the same table as an in-process flight, a worker killed mid-chunk rerun by Ray, a
partly finished campaign resumed on Ray, a bad spec refused before Ray is touched."""

from __future__ import annotations

import subprocess
import sys

import pytest

from analysis.campaign import load_spec
from analysis.campaign_engine import read_results, run_campaign
from tests.test_campaign_engines import ROOT, _reference, _spec_file, assert_same_table

ray = pytest.importorskip("ray")
pytest.importorskip("pyarrow")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def spec_and_ref(tmp_path_factory):
    p = _spec_file(tmp_path_factory.mktemp("spec"))
    return p, _reference(p)


def test_ray_same_table_after_a_killed_worker(local_ray, spec_and_ref, tmp_path):
    path, ref = spec_and_ref
    marker = tmp_path / "killed"
    res = run_campaign(load_spec(path), tmp_path / "out", engine="ray", workers=2,
                       chunk_runs=3, kill_once=(str(marker), 2), report=False)
    assert marker.exists()  # the worker that took chunk 2 died; Ray ran the task again
    assert res.chunks == 4
    assert_same_table(read_results(res.results), ref)


def test_ray_resumes_a_partly_finished_campaign(local_ray, spec_and_ref, tmp_path):
    path, ref = spec_and_ref
    out = tmp_path / "out"
    run_campaign(load_spec(path), out, engine="local", workers=1, chunk_runs=4, report=False)
    chunks = sorted((out / "chunks").glob("part-*.parquet"))
    lost = chunks[1]
    lost.unlink()  # as if the campaign had been killed before this chunk was written
    (out / "results.parquet").unlink()
    kept = {p.name: p.stat().st_mtime_ns for p in chunks if p != lost}
    res = run_campaign(load_spec(path), out, engine="ray", workers=2, report=False)
    assert res.skipped == len(kept) and res.chunks == len(chunks)
    for name, mtime in kept.items():
        assert (out / "chunks" / name).stat().st_mtime_ns == mtime
    assert lost.exists()
    assert_same_table(read_results(res.results), ref)


def test_ray_px4_campaign_same_table(local_ray, tmp_path):
    """``controller = "px4"`` on Ray: the in-process table."""
    path = _spec_file(tmp_path, controller="px4")
    res = run_campaign(load_spec(path), tmp_path / "out", engine="ray", workers=2,
                       chunk_runs=5, report=False)
    assert_same_table(read_results(res.results), _reference(path))


def test_ray_cli_refuses_a_bad_spec(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(_spec_file(tmp_path).read_text().replace('"loguniform"', '"lognormal"'))
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "campaign.py"), str(p), "--engine",
                        "ray", "--out", str(tmp_path / "o")], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2
    assert "[vehicle] tau_scale.dist" in r.stderr and "lognormal" in r.stderr
    assert "Traceback" not in r.stderr
