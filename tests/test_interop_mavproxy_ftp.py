"""Real MAVProxy with its FTP module, as a user runs it: its parameter download tries MAVLink
FTP first (``@PARAM/param.pck``); the flight controller answers with a NAK at once, so MAVProxy
falls back to PARAM_REQUEST_LIST without waiting for its FTP timeout (about 12 s when the
request is ignored, docs/FLIGHT_CONTROLLER.md).

Timing: the time from MAVProxy first seeing the vehicle to all parameters received is
measured and printed (about 1-2 s here). The assertion is on the mechanism and is loose on
time: the NAK reached MAVProxy (no "FTP: request timed out"), every parameter arrived, and it
took less than 9 s, well below the 12 s an ignored request costs, so a loaded CI machine does
not fail it while a vehicle that ignores FTP always does.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from fc.params.store import ParamStore
from tests import test_interop_mavproxy as mpx
from tests.sitl_pair import SitlPair, free_udp_port, wait_for

mavproxy_path = mpx.mavproxy_path


def test_mavproxy_fetches_every_parameter_at_once_with_ftp_on(
    tmp_path: Path, mavproxy_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(mpx, "MODULES", mpx.MODULES + ",ftp")
    pair = SitlPair(tmp_path)
    pair.gcs_port = free_udp_port()
    mp = mpx.MavProxy(mavproxy_path, pair.gcs_port, tmp_path)
    n_params = len(ParamStore(None))
    try:
        started = wait_for(lambda: mp.seen("Connect") or mp.proc.poll() is not None, 20.0)
        if not started or mp.proc.poll() is not None:
            pytest.skip(f"MAVProxy cannot start: {mp.output()[-800:]}")
        pair.start()
        assert wait_for(lambda: mp.seen("online system 1"), 15.0), mp.output() + pair.logs()
        t0 = time.monotonic()
        # MAVProxy downloads the parameters by itself on connect (FTP first)
        done = wait_for(lambda: mp.seen(f"Received {n_params} parameters"), 20.0)
        took = time.monotonic() - t0
        print(f"MAVProxy: all {n_params} parameters {took:.2f} s after seeing the vehicle")
        assert done, mp.output()
        assert not mp.seen("FTP: request timed out"), mp.output()
        assert not mp.seen("fence breach"), mp.output()
        assert took < 9.0, f"{took:.1f} s: the fallback waited for an FTP timeout"
    finally:
        mp.close()
        pair.stop()
