#!/usr/bin/env python3
"""Where a Dask LocalCluster worker's own CPU goes, outside the task (issue 16, Dask against
local). Two probes, each a ratio of variants measured in the same run:

    .venv/bin/python tools/probe_dask_worker.py threads [--seconds 5] [--rounds 2]
    .venv/bin/python tools/probe_dask_worker.py start [--rounds 2]

``threads``: one worker whose task thread spins in Python for ``--seconds``; the CPU the
worker's *other* threads (event loop: profiler sampling, the tick probe, memory and system
monitors, heartbeats) use meanwhile, per wall-second, for distributed's defaults and with the
settings of ``analysis.campaign_engine.DASK_LOCAL_CONFIG`` switched on one by one.

``start``: a LocalCluster of 2 workers per multiprocessing method (spawn, distributed's
default; forkserver with the campaign's preload, the engine's): seconds until the cluster is up
and until both workers have loaded the campaign's compiled kernels, the workers' CPU by then,
and the teardown. (The forkserver persists in this process: its first round is the cold
start a one-campaign run pays.)
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import analysis.campaign  # noqa: E402,F401  (what the campaign driver has imported)
from analysis.campaign_engine import DASK_LOCAL_CONFIG, _forkserver_preload  # noqa: E402

THREAD_VARIANTS: dict[str, dict[str, Any]] = {
    "distributed defaults": {},
    "profiler off": {"distributed.worker.profile.enabled": False},
    "+ tick 1 s": {"distributed.worker.profile.enabled": False,
                   "distributed.admin.tick.interval": "1s"},
    "+ monitors 1 s / 2 s (the engine's)": {
        k: v for k, v in DASK_LOCAL_CONFIG.items() if "environ" not in k
        and "multiprocessing" not in k},
}


def spin(seconds: float) -> dict[str, float]:
    """Spin in Python for ``seconds``; the process's CPU outside this thread meanwhile."""
    c0, th0, t0 = time.process_time(), time.thread_time(), time.perf_counter()
    x = 0
    while time.perf_counter() - t0 < seconds:
        for i in range(1000):
            x += i
    wall = time.perf_counter() - t0
    th = time.thread_time() - th0
    return {"other_s": time.process_time() - c0 - th, "thread_s": th, "wall_s": wall}


def warm_kernels() -> float:
    """Load the campaign's compiled kernels (as a worker's first chunk does); the worker's
    CPU seconds after it."""
    import fc.control.px4.vector_compiled as pvc
    import fc.control.vector_compiled as vc
    from analysis.campaign_engine import _own_cpu

    for mod in (vc, pvc):
        for v in vars(mod).values():
            if type(v).__name__ == "LazyKernel":
                v.get()
    return _own_cpu()


def _cluster(cfg: dict[str, Any], n: int) -> Any:
    import dask
    from distributed import LocalCluster

    with dask.config.set(cfg):
        _forkserver_preload()
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                            dashboard_address=None, silence_logs=logging.CRITICAL)


def threads(seconds: float, rounds: int) -> None:
    from distributed import Client

    for r in range(rounds):
        for name, cfg in THREAD_VARIANTS.items():
            cluster = _cluster({**cfg, "distributed.worker.multiprocessing-method": "spawn"}, 1)
            client = Client(cluster)
            client.submit(spin, 0.5, pure=False).result()
            m = client.submit(spin, seconds, pure=False).result()
            client.close()
            cluster.close()
            print(f"round {r + 1} {name:38s} load {os.getloadavg()[0]:4.1f}: other threads "
                  f"{1e3 * m['other_s'] / m['wall_s']:5.1f} ms CPU per wall-second "
                  f"(task thread {m['thread_s'] / m['wall_s']:.2f} of a core)", flush=True)


def start(rounds: int) -> None:
    from distributed import Client

    variants = {"spawn (distributed's default)":
                {"distributed.worker.multiprocessing-method": "spawn"},
                "forkserver + preload (the engine's)": DASK_LOCAL_CONFIG}
    for r in range(rounds):
        for name, cfg in variants.items():
            t0 = time.perf_counter()
            cluster = _cluster(cfg, 2)
            client = Client(cluster)
            t1 = time.perf_counter()
            ws = list(client.scheduler_info()["workers"])
            cpu = client.gather([client.submit(warm_kernels, pure=False, workers=[w])
                                 for w in ws])
            t2 = time.perf_counter()
            client.close()
            cluster.close()
            t3 = time.perf_counter()
            print(f"round {r + 1} {name:36s} load {os.getloadavg()[0]:4.1f}: up {t1 - t0:5.2f} "
                  f"s, kernels loaded {t2 - t0:5.2f} s, workers' CPU by then "
                  f"{sum(cpu):4.2f} s, teardown {t3 - t2:4.2f} s", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("probe", choices=("threads", "start"))
    ap.add_argument("--seconds", type=float, default=5.0, help="spin time (threads)")
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args(argv)
    if a.probe == "threads":
        threads(a.seconds, a.rounds)
    else:
        start(a.rounds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
