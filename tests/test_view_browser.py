"""The live view in a real browser: headless Chromium loads the page during a real flight.

One real-time flight (the launcher with ``--view``: simulator and flight controller as real
processes) of a short scenario whose targets all differ; Chromium (Debian's package, software
rendering) screenshots the page twice, a step apart. The vehicle (its arm colour) and the plots'
lines are drawn in both, and the pixels where the vehicle is differ between them. The same
flight's tlog then feeds the replay server and the console's step lines.

Skips, saying why, only where no chromium can be had (``bash scripts/browser.sh`` installs it).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "tools" / "sitl_launch.py"
ARM_RGB = (0x37, 0x47, 0x4F)  # the vehicle's arms on the page (view/page.html)
ERROR_RGB = (0x1F, 0x77, 0xB4)  # the attitude-error line
TARGETS = [(20, 0, 0), (0, -20, 30), (-15, 0, 60), (0, 20, 20), (20, 10, -10), (0, 0, 40),
           (-15, -15, 10)]


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _scenario(path: Path) -> Path:
    lines = ['name = "view test"', "settle_s = 1.0", "thrust = 0.52", "", "[[event]]",
             "t = 0.2", "arm = true"]
    for k, (r, p, y) in enumerate(TARGETS):
        lines += ["", "[[event]]", f"t = {0.5 + 1.2 * k:.1f}", f"euler_deg = [{r}, {p}, {y}]"]
    lines += ["", "[[event]]", f"t = {0.5 + 1.2 * len(TARGETS):.1f}", "disarm = true"]
    path.write_text("\n".join(lines) + "\n")
    return path


def _get(url: str) -> dict[str, Any]:
    with urllib.request.urlopen(url, timeout=5) as r:
        obj: dict[str, Any] = json.loads(r.read())
        return obj


def _screenshot(chromium: str, url: str, out: Path, profile: Path) -> np.ndarray:
    from PIL import Image

    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--no-first-run", f"--user-data-dir={profile}", "--use-gl=swiftshader",
           "--enable-unsafe-swiftshader", "--virtual-time-budget=1500",
           "--window-size=1260,720", f"--screenshot={out}", url]
    subprocess.run(cmd, capture_output=True, timeout=60, check=False)
    assert out.is_file(), f"chromium wrote no screenshot ({' '.join(cmd)})"
    return np.asarray(Image.open(out).convert("RGB")).astype(np.int16)


def _mask(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 12) -> np.ndarray:
    return np.all(np.abs(img - np.array(rgb)) <= tol, axis=2)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    chromium = _chromium()
    if chromium is None:
        pytest.skip("no chromium on PATH: `bash scripts/browser.sh` installs Debian's chromium")
    tmp = tmp_path_factory.mktemp("view")
    scen = _scenario(tmp / "view.toml")
    proc = subprocess.Popen(
        [sys.executable, str(LAUNCH), "--scenario", str(scen), "--realtime", "--view", "0",
         "--can", "none", "--log-dir", str(tmp / "logs")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
        start_new_session=True,
    )
    err: list[str] = []
    url: list[str] = []
    got_url = threading.Event()

    def read_err() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            err.append(line)
            if "live view on " in line:
                url.append(line.split("live view on ")[1].split()[0])
                got_url.set()

    threading.Thread(target=read_err, daemon=True).start()
    try:
        assert got_url.wait(30), "no view address printed: " + "".join(err)
        base = url[0]
        deadline = time.monotonic() + 30
        while True:  # the flight is armed and past its first step
            d = _get(base + "data?since=0")
            lockstep = d["lockstep"]
            if d["frame"]["armed"] and d["frame"]["t"] > 1.0:
                break
            assert time.monotonic() < deadline, f"the view saw no armed flight: {d['frame']}"
            time.sleep(0.2)
        shots = []
        times = []
        for k in range(2):
            t_before = _get(base + "data?since=999999999")["frame"]["t"]
            shots.append(_screenshot(chromium, base, tmp / f"shot{k}.png", tmp / f"profile{k}"))
            times.append(t_before)
            if k == 0:
                # at least one step later: every target differs from every other
                while _get(base + "data?since=999999999")["frame"]["t"] < t_before + 1.5:
                    time.sleep(0.1)
        assert proc.stdout is not None
        out = proc.stdout.read()  # until the launcher exits (the flight's end and its table)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=20)
    logs = sorted((tmp / "logs").glob("*.tlog"))
    return {"shots": shots, "times": times, "stdout": out, "stderr": "".join(err),
            "code": proc.returncode, "tlog": logs[-1] if logs else None, "dir": tmp,
            "lockstep": lockstep}


def test_browser_draws_the_vehicle_and_plots_and_they_move(flight: dict[str, Any]) -> None:
    a, b = flight["shots"]
    assert a.shape == b.shape
    arm_a, arm_b = _mask(a, ARM_RGB), _mask(b, ARM_RGB)
    # the vehicle is drawn in both (a few hundred pixels of thick arm lines)
    assert arm_a.sum() > 200 and arm_b.sum() > 200, (arm_a.sum(), arm_b.sum())
    # ... in the left half (the 3-D view), and the plots' error line in the right half
    w = a.shape[1]
    assert arm_a[:, : w // 2].sum() > 0.95 * arm_a.sum()
    err_a, err_b = _mask(a, ERROR_RGB, 20), _mask(b, ERROR_RGB, 20)
    assert err_a[:, w // 2 :].sum() > 100 and err_b[:, w // 2 :].sum() > 100
    # where the vehicle is, the two screenshots differ: it moved (a step apart)
    ys, xs = np.nonzero(arm_a | arm_b)
    box_a = a[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
    box_b = b[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
    changed = np.any(box_a != box_b, axis=2).mean()
    assert changed > 0.02, f"only {changed:.1%} of the vehicle's pixels changed"
    assert np.logical_xor(arm_a, arm_b).sum() > 100
    # and the plots moved on too (new samples drawn)
    assert np.any(a[:, w // 2 :] != b[:, w // 2 :], axis=2).mean() > 0.005


def test_the_flight_under_the_view_is_a_normal_run(flight: dict[str, Any]) -> None:
    # flown to its end and reported (whether every step settles in real time on a loaded
    # two-core machine, with two cold browsers started during the flight, is not the view's
    # property; the lockstep flights of tests/test_view.py check it)
    assert flight["code"] in (0, 1), flight["stderr"][-3000:]
    assert "result: " in flight["stdout"] and "steps settled within 2 deg" in flight["stdout"]
    # one console line per step, each naming its target
    lines = [x for x in flight["stderr"].splitlines() if x.startswith("step ")]
    assert len(lines) == len(TARGETS), flight["stderr"]
    for line, (r, p, y) in zip(lines, TARGETS, strict=True):
        assert f"to r {r} p {p} y {y};" in line, line


def test_replay_serves_every_sample_of_the_flight(flight: dict[str, Any]) -> None:
    from view.server import ViewServer

    tlog = flight["tlog"]
    assert tlog is not None
    server = ViewServer(tlog, follow=False).start()
    try:
        d = _get(server.url + "data?since=0")
    finally:
        server.stop()
    assert d["mode"] == "replay"
    t = np.array([row[0] for row in d["samples"]])
    duration = 0.5 + 1.2 * len(TARGETS)
    assert t[0] < 0.5 and t[-1] > duration - 0.1
    assert np.all(np.diff(t) >= 0)
    # 50 samples per simulated second (plus one at each new target)
    assert len(t) == pytest.approx((t[-1] - t[0]) / 0.02, rel=0.1)
    ix = {c: i for i, c in enumerate(d["columns"])}
    rows = np.array(d["samples"])
    # the rate setpoint (ATTITUDE_TARGET's body rates) reaches the limit in the big steps
    sp = np.abs(rows[:, [ix["sp_p"], ix["sp_q"], ix["sp_r"]]]).max()
    from fc.params.table import default_params

    limit = d["rate_max_dps"] or default_params().rate_max_dps
    assert sp == pytest.approx(np.radians(limit), rel=0.05)


def test_the_page_is_told_whether_the_flight_runs_in_lockstep(
    flight: dict[str, Any], tmp_path: Path
) -> None:
    """The page keeps its refresh within a CPU budget in lockstep (view/page.html, pollMs):
    the server says which, from the launcher; a real-time flight (the fixture's) is not."""
    assert flight["lockstep"] is False
    scen = _scenario(tmp_path / "view.toml")
    proc = subprocess.Popen(
        [sys.executable, str(LAUNCH), "--scenario", str(scen), "--view", "0", "--can", "none",
         "--log-dir", str(tmp_path / "logs")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
        start_new_session=True,
    )
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            if "live view on " in line:
                d = _get(line.split("live view on ")[1].split()[0] + "data?since=0")
                break
        else:
            raise AssertionError("no view address printed")
        assert d["lockstep"] is True and d["mode"] == "live"
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=30)
