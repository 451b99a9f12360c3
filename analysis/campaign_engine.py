"""Spread a campaign's chunks over an engine and keep what they return (the I/O shell around
:func:`analysis.campaign.fly_chunk`).

Engines (``engine=``):

- ``"local"``: processes on this machine (``concurrent.futures`` over ``multiprocessing``);
  needs nothing beyond the project. A worker that dies breaks the pool: the pool is rebuilt and
  the chunks it held are sent again.
- ``"dask"``: Dask distributed. A ``LocalCluster`` of ``workers`` single-threaded worker
  processes by default, or the scheduler at ``address``. Each chunk is one task with
  ``retries``; a worker lost mid-task is replaced by its nanny and the scheduler reruns the task.
- ``"ray"``: Ray. A local ``ray.init(num_cpus=workers)`` by default, or the cluster at
  ``address``. Each chunk is one task with ``max_retries`` (rerun when its worker dies).

Whatever the engine, the driver (this process) writes each finished chunk to
``OUT/chunks/part-NNNNNN.parquet`` atomically (a temporary file in the same directory, then
``os.replace``), so a killed campaign loses no finished chunk, and a rerun with the same
``OUT`` skips the chunks on disk. ``OUT/campaign.json`` records the spec's digest, the kernel
and the chunk size: resuming with another spec is refused, and a resumed campaign keeps the
chunking it started with. When every chunk is in, ``OUT/results.parquet`` (the chunks in run
order), ``OUT/summary.json`` and ``OUT/report.html`` are written, each atomically.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from analysis.campaign import (
    CampaignSpec,
    SpecError,
    chunk_edges,
    default_chunk_runs,
    resolve_kernel,
    run_chunk_task,
    table_columns,
)

__all__ = ["ENGINES", "CampaignResult", "EngineError", "Progress", "run_campaign"]

ENGINES = ("local", "dask", "ray")
MAX_ATTEMPTS = 4
"""Attempts per chunk (the first and three retries) before the campaign gives up on it."""


class EngineError(RuntimeError):
    """An engine could not be started or lost a chunk too often; the message says which."""


@dataclass(frozen=True)
class Progress:
    """Where a campaign stands: chunks and runs done (of the total), chunks skipped because
    they were on disk, seconds since the start, and the runs flown in this session."""

    chunks_done: int
    chunks_total: int
    runs_done: int
    runs_total: int
    skipped: int
    elapsed_s: float
    runs_flown: int

    @property
    def eta_s(self) -> float | None:
        """Seconds to go at this session's rate (None before the first chunk)."""
        if self.runs_flown <= 0 or self.elapsed_s <= 0.0:
            return None
        return (self.runs_total - self.runs_done) / (self.runs_flown / self.elapsed_s)


@dataclass
class CampaignResult:
    """What :func:`run_campaign` did: the output paths and the counts."""

    out: Path
    results: Path
    summary: Path
    report: Path | None
    chunks: int
    skipped: int
    retried: int
    wall_s: float
    kernel: str
    chunk_runs: int
    engine: str
    workers: int
    extra: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------------------- files


def _atomic_write(path: Path, write: Callable[[str], None]) -> None:
    """Write ``path`` through ``write(tmp_name)`` on a temporary file beside it, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _write_text(path: Path, text: str) -> None:
    def w(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)

    _atomic_write(path, w)


def _pa() -> Any:
    try:
        import pyarrow as pa  # type: ignore[import-untyped, unused-ignore]
        import pyarrow.parquet as pq  # type: ignore[import-untyped, unused-ignore]
    except ImportError:
        raise EngineError(
            "campaign results need pyarrow: pip install -e '.[campaign]'"
        ) from None
    return pa, pq


def columns_to_table(cols: dict[str, Any], order: list[str]) -> Any:
    """A chunk's columns (numpy) as a pyarrow table in ``order``."""
    pa, _ = _pa()
    arrays = {}
    for c in order:
        v = cols[c]
        if v.dtype == object:
            arrays[c] = pa.array([str(x) for x in v], type=pa.string())
        else:
            arrays[c] = pa.array(v)
    return pa.table(arrays)


def _chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"part-{k:06d}.parquet"


def _write_chunk(out: Path, k: int, table: Any) -> None:
    _, pq = _pa()
    _atomic_write(_chunk_path(out, k), lambda tmp: pq.write_table(table, tmp))


def _manifest(out: Path, spec: CampaignSpec, kernel: str, chunk_runs: int) -> tuple[str, int]:
    """Create or check ``OUT/campaign.json``; returns the kernel and chunk size to use."""
    path = out / "campaign.json"
    if path.exists():
        try:
            m = json.loads(path.read_text(encoding="utf-8"))
            old_digest, old_kernel, old_chunk = m["digest"], m["kernel"], int(m["chunk_runs"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SpecError(
                f"{path}: unreadable campaign record ({e}); use another --out"
            ) from None
        if old_digest != spec.digest():
            raise SpecError(
                f"{out}: holds another campaign (its spec differs from this one); "
                "use another --out, or the spec it was started with"
            )
        return old_kernel, old_chunk
    _write_text(path, json.dumps({
        "digest": spec.digest(), "kernel": kernel, "chunk_runs": chunk_runs, "runs": spec.runs,
        "points": spec.points, "spec": spec.raw,
    }, indent=1, default=str))
    return kernel, chunk_runs


# ------------------------------------------------------------------------------- engines

Task = tuple[int, int, int]  # chunk index, first run, stop run
Submit = Callable[[list[Task]], Iterator[tuple[int, dict[str, Any]]]]


def _local(raw: Any, kernel: str, workers: int, kill: Any) -> tuple[Submit, Callable[[], None],
                                                                    list[int]]:
    """Processes on this machine; a broken pool (a worker died) is rebuilt, its chunks resent."""
    import multiprocessing as mp

    retried = [0]
    pool: list[ProcessPoolExecutor] = []

    def new_pool() -> ProcessPoolExecutor:
        p = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"))
        pool[:] = [p]
        return p

    def run(tasks: list[Task]) -> Iterator[tuple[int, dict[str, Any]]]:
        attempts = {t[0]: 0 for t in tasks}
        todo = list(tasks)
        p = new_pool()
        live: dict[Future[Any], Task] = {}
        while todo or live:
            while todo and len(live) < 2 * workers:  # keep each worker one chunk ahead
                t = todo.pop(0)
                attempts[t[0]] += 1
                live[p.submit(run_chunk_task, raw, kernel, t[1], t[2], kill)] = t
            done, _ = wait(list(live), return_when=FIRST_COMPLETED)
            broken = False
            for f in done:
                t = live.pop(f)
                try:
                    res = f.result()
                except BrokenProcessPool:
                    broken = True
                    _retry(t, attempts, todo, retried)
                    continue
                yield t[0], res
            if broken:  # every chunk still in the dead pool goes out again
                for t in live.values():
                    _retry(t, attempts, todo, retried, count=False)
                live.clear()
                p.shutdown(wait=False, cancel_futures=True)
                p = new_pool()

    def close() -> None:
        for p in pool:
            p.shutdown(wait=True, cancel_futures=True)

    return run, close, retried


def _retry(t: Task, attempts: dict[int, int], todo: list[Task], retried: list[int],
           count: bool = True) -> None:
    if not count:
        attempts[t[0]] -= 1  # lost with the pool, not its own fault
    if attempts[t[0]] >= MAX_ATTEMPTS:
        raise EngineError(f"chunk {t[0]} (runs {t[1]}..{t[2] - 1}) lost its worker "
                          f"{attempts[t[0]]} times; giving up")
    retried[0] += 1
    todo.insert(0, t)


DASK_LOCAL_CONFIG: dict[str, Any] = {
    # The worker's statistical profiler samples the task thread's stack every 10 ms (about
    # 13 ms of CPU per second of task, measured: docs/CAMPAIGNS.md); nobody reads it here.
    "distributed.worker.profile.enabled": False,
    # The event-loop responsiveness probe (every 20 ms; about 10 ms of CPU a second) and the
    # memory (100 ms) and system (500 ms) monitors, at a pace a campaign's chunk of seconds
    # needs: a worker still restarts past its memory limit, within a second.
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    # The worker process's environment as the local engine's: Dask sets
    # MALLOC_TRIM_THRESHOLD_=65536 (which also freezes glibc's dynamic mmap threshold at
    # 128 KiB; no difference measured here, unset for parity). The BLAS/OpenMP pins
    # (1 thread) stay; numba's is pinned too (no kernel is parallel).
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.nanny.pre-spawn-environ.NUMBA_NUM_THREADS": 1,
    # Workers forked from one forkserver that has imported distributed and the campaign's
    # modules (FORKSERVER_PRELOAD), instead of a fresh interpreter each importing them
    # (spawn): the cluster is up in about a third of the time, and a worker restarted after a
    # kill starts as fast. The forkserver is single-threaded (a fork of this driver, which
    # runs the scheduler's threads, would not be safe) and stays for later clusters.
    "distributed.worker.multiprocessing-method": "forkserver",
}
"""Dask settings for the LocalCluster the dask engine starts (workers of one thread that fly
chunks of seconds). A cluster at ``--address`` keeps its own configuration."""

FORKSERVER_PRELOAD = ("distributed", "analysis.campaign")
"""Modules the forkserver imports once for every LocalCluster worker it forks."""


def _own_cpu() -> float:
    """This process's CPU seconds (user + system), as a Dask worker reports them."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _forkserver_preload() -> None:
    """Under ``DASK_LOCAL_CONFIG``: let distributed pick its multiprocessing context (which
    sets its own forkserver preload once), then preload the campaign's modules too. Only
    effective before the forkserver has started (its first worker)."""
    import dask
    from distributed.utils import get_mp_context

    ctx = get_mp_context()
    if dask.config.get("distributed.worker.multiprocessing-method") == "forkserver":
        ctx.set_forkserver_preload(list(FORKSERVER_PRELOAD))


def _dask(raw: Any, kernel: str, workers: int, address: str | None, kill: Any,
          stats: dict[str, Any]) -> tuple[Submit, Callable[[], None], list[int]]:
    try:
        import logging

        import dask
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise EngineError("--engine dask needs Dask: pip install -e '.[campaign-dask]'") from None
    cluster = None
    try:
        if address:
            client = Client(address, timeout=10)
        else:
            with dask.config.set(DASK_LOCAL_CONFIG):  # the nannies hand it to their workers
                _forkserver_preload()
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1,
                                       processes=True, dashboard_address=None,
                                       silence_logs=logging.CRITICAL)
            client = Client(cluster)
    except (OSError, TimeoutError) as e:
        raise EngineError(f"dask: cannot reach a scheduler at {address or 'a LocalCluster'}: {e}"
                          ) from None
    retried = [0]

    def run(tasks: list[Task]) -> Iterator[tuple[int, dict[str, Any]]]:
        futs = {}
        for t in tasks:
            f = client.submit(run_chunk_task, raw, kernel, t[1], t[2], kill, pure=False,
                              retries=MAX_ATTEMPTS - 1, key=f"campaign-chunk-{t[0]}-{os.getpid()}")
            futs[f] = t
        for f in as_completed(futs):
            t = futs[f]
            try:
                res = f.result()
            except Exception as e:  # KilledWorker after the retries, or a task error
                raise EngineError(f"dask: chunk {t[0]} failed: {type(e).__name__}: {e}") from None
            yield t[0], res
            f.release()

    def close() -> None:
        if cluster is not None:  # its workers' CPU (forkserver children: not in our rusage)
            try:
                stats["workers_cpu_s"] = float(sum(client.run(_own_cpu).values()))
            except Exception:  # a worker gone at the end: no figure, nothing lost
                pass
        client.close()
        if cluster is not None:
            cluster.close()

    return run, close, retried


def _ray(raw: Any, kernel: str, workers: int, address: str | None,
         kill: Any) -> tuple[Submit, Callable[[], None], list[int]]:
    try:
        import ray  # type: ignore[import-untyped, import-not-found, unused-ignore]
    except ImportError:
        raise EngineError("--engine ray needs Ray: pip install -e '.[campaign-ray]'") from None
    started = False
    if not ray.is_initialized():
        try:
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise EngineError(f"ray: cannot start or reach {address or 'a local Ray'}: {e}"
                              ) from None
        started = True
    task = ray.remote(num_cpus=1, max_retries=MAX_ATTEMPTS - 1)(run_chunk_task)
    retried = [0]

    def run(tasks: list[Task]) -> Iterator[tuple[int, dict[str, Any]]]:
        raw_ref = ray.put(raw)
        refs = {task.remote(raw_ref, kernel, t[1], t[2], kill): t for t in tasks}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for r in done:
                t = refs.pop(r)
                try:
                    res = ray.get(r)
                except Exception as e:  # retries exhausted, or a task error
                    raise EngineError(f"ray: chunk {t[0]} failed: {type(e).__name__}: {e}"
                                      ) from None
                yield t[0], res

    def close() -> None:
        if started:
            ray.shutdown()

    return run, close, retried


# ------------------------------------------------------------------------------- driver


def run_campaign(
    spec: CampaignSpec,
    out: str | Path,
    *,
    engine: str = "local",
    workers: int | None = None,
    address: str | None = None,
    chunk_runs: int | None = None,
    progress: Callable[[Progress], None] | None = None,
    report: bool = True,
    kill_once: tuple[str, int] | None = None,
) -> CampaignResult:
    """Fly ``spec`` on ``engine``, writing into ``out`` (resuming what is there).

    ``workers``: processes (local), worker processes of the LocalCluster (dask) or CPUs of the
    local Ray (default: the usable CPUs). ``address``: a Dask scheduler or Ray cluster instead of
    a local one. ``chunk_runs``: runs per chunk (default :func:`default_chunk_runs`; a resumed
    campaign keeps its own). ``progress`` is called after each chunk. ``kill_once=(marker,
    chunk)``: fault injection for tests: the worker that first takes chunk ``chunk`` kills its
    own process (once: it leaves ``marker`` behind).

    Raises:
        SpecError: ``out`` holds another campaign.
        EngineError: an unknown engine, a missing engine package, an unreachable cluster, or a
            chunk that failed on every attempt.
    """
    if engine not in ENGINES:
        raise EngineError(f"unknown engine {engine!r} (known: {', '.join(ENGINES)})")
    n_workers = workers or _usable_cpus()
    if n_workers < 1:
        raise EngineError(f"--workers must be >= 1, got {n_workers}")
    _pa()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    kernel = resolve_kernel(spec.kernel)
    size = chunk_runs or default_chunk_runs(spec, n_workers)
    kernel, size = _manifest(out, spec, kernel, size)
    edges = chunk_edges(spec, size)
    todo = [(k, a, b) for k, (a, b) in enumerate(edges) if not _chunk_path(out, k).exists()]
    skipped = len(edges) - len(todo)
    runs_done = sum(b - a for k, (a, b) in enumerate(edges) if _chunk_path(out, k).exists())
    order = table_columns(spec)
    t0 = time.perf_counter()
    kill = None
    if kill_once is not None:
        k = kill_once[1]
        kill = (kill_once[0], edges[k][0]) if 0 <= k < len(edges) else None
    flown = 0
    retried: list[int] = [0]
    stats: dict[str, Any] = {}
    if todo:
        if engine == "local":
            run, close, retried = _local(spec.raw, kernel, n_workers, kill)
        elif engine == "dask":
            run, close, retried = _dask(spec.raw, kernel, n_workers, address, kill, stats)
        else:
            run, close, retried = _ray(spec.raw, kernel, n_workers, address, kill)
        done = skipped
        try:
            for k, cols in run(todo):
                _write_chunk(out, k, columns_to_table(cols, order))
                a, b = edges[k]
                done += 1
                runs_done += b - a
                flown += b - a
                if progress is not None:
                    progress(Progress(done, len(edges), runs_done, spec.runs, skipped,
                                      time.perf_counter() - t0, flown))
            wall = time.perf_counter() - t0  # the last chunk is on disk
        finally:
            t_close = time.perf_counter()
            close()
            close_s = time.perf_counter() - t_close
    else:
        wall, close_s = time.perf_counter() - t0, 0.0
    results = out / "results.parquet"
    _atomic_write(results, lambda tmp: _gather(out, len(edges), tmp))
    _, pq = _pa()
    table = pq.read_table(results)
    steps = spec.points * flown * round(spec.duration_s / spec.dt_ctrl_s)
    run_info = {
        "engine": engine, "workers": n_workers, "address": address, "kernel": kernel,
        "chunk_runs": size, "chunks": len(edges), "chunks_skipped": skipped,
        "chunks_retried": retried[0], "wall_s": wall, "close_s": close_s, "runs_flown": flown,
        "vehicle_control_steps_per_s": steps / wall if wall > 0 and flown else None,
        **stats,
    }
    from analysis.campaign_report import summarize, write_report

    summary = summarize(spec, _table_to_numpy(table), run_info)
    _write_text(out / "summary.json", json.dumps(summary, indent=1, default=_json_default))
    rep = None
    if report:
        rep = out / "report.html"
        html = write_report(spec, _table_to_numpy(table), summary)
        _write_text(rep, html)
    return CampaignResult(out, results, out / "summary.json", rep, len(edges), skipped,
                          retried[0], wall, kernel, size, engine, n_workers, run_info)


def _gather(out: Path, n: int, dest: str) -> None:
    """The chunks, in run order, into one Parquet file (one row group per chunk, streamed: the
    driver never holds more than one chunk)."""
    _, pq = _pa()
    writer = None
    try:
        for k in range(n):
            p = _chunk_path(out, k)
            if not p.exists():
                raise EngineError(f"{p}: missing after the run (a chunk was lost)")
            t = pq.read_table(p)
            if writer is None:
                writer = pq.ParquetWriter(dest, t.schema)
            writer.write_table(t)
    finally:
        if writer is not None:
            writer.close()


def _table_to_numpy(table: Any) -> dict[str, np.ndarray]:
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}


def read_results(path: str | Path) -> dict[str, np.ndarray]:
    """``results.parquet`` as numpy columns."""
    _, pq = _pa()
    return _table_to_numpy(pq.read_table(path))


def _json_default(x: Any) -> Any:
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


# ------------------------------------------------------------------------------- plain maps


def map_tasks(
    fn: Callable[[Any], Any], items: list[Any], *, engine: str = "local",
    workers: int | None = None, address: str | None = None,
) -> list[Any]:
    """``[fn(x) for x in items]`` on an engine (the same three as campaigns; ``fn`` must be
    importable by the workers, i.e. defined in a module, and ``items`` picklable), in order.
    For small sweeps whose results need no chunk files (tools/sweep_gains.py).

    Raises:
        EngineError: unknown or missing engine, or a task that failed (its error named).
    """
    if engine not in ENGINES:
        raise EngineError(f"unknown engine {engine!r} (known: {', '.join(ENGINES)})")
    n = workers or _usable_cpus()
    if not items:
        return []
    if engine == "local":
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("fork")) as ex:
            try:
                return list(ex.map(fn, items))
            except BrokenProcessPool as e:
                raise EngineError(f"local: a worker died: {e}") from None
    if engine == "dask":
        try:
            import logging

            from distributed import Client, LocalCluster
        except ImportError:
            raise EngineError("--engine dask needs Dask: pip install -e '.[campaign-dask]'"
                              ) from None
        cluster = None if address else LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
            silence_logs=logging.CRITICAL)
        client = Client(address or cluster)
        try:
            futs = client.map(fn, items, pure=False, retries=MAX_ATTEMPTS - 1)
            return list(client.gather(futs))
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    try:
        import ray  # type: ignore[import-untyped, import-not-found, unused-ignore]
    except ImportError:
        raise EngineError("--engine ray needs Ray: pip install -e '.[campaign-ray]'") from None
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=n, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=MAX_ATTEMPTS - 1)(fn)
        return list(ray.get([task.remote(x) for x in items]))
    finally:
        if started:
            ray.shutdown()
