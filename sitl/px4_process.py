"""Start and stop a PX4 v1.16.1 SITL process headless (docs/PX4_SITL.md).

`Px4Sitl` runs ``BUILD/bin/px4 -d -i N -w WORKDIR BUILD/etc`` (daemon mode: no pxh shell on
stdin; ``-w`` its working directory, where it keeps parameters.bson, dataman and logs; the
rootfs ``BUILD/etc`` is symlinked into it by PX4) with ``PX4_SIM_MODEL=none_iris`` (airframe
10016: PX4 then connects to a simulator on TCP 4560 + N), the vehicle's parameters as
``PX4_PARAM_*`` variables (sitl/px4_params.py), its output to ``WORKDIR/px4.log``.
Ports of instance N (ROMFS px4-rc.mavlink): ground station UDP 18570+N -> 14550, offboard API
14580+N -> 14540+N; system id N+1.

The build directory comes from the argument or ``$PX4_BUILD_DIR``; `find_px4_binary` says
clearly what is missing. One PX4 per instance per machine (PX4 refuses a second server for the
same instance: its lock is /tmp/px4_lock-N), so `start` refuses when the instance's ground
station port is already bound.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Mapping
from pathlib import Path

ENV_BUILD_DIR = "PX4_BUILD_DIR"

#: What a fresh start deletes from the working directory (saved parameters, missions, logs).
FRESH_FILES = ("parameters.bson", "parameters_backup.bson", "dataman", "eeprom", "log")


class Px4NotFound(RuntimeError):
    """No PX4 SITL build where one was looked for (the message says where and how to build)."""


class Px4StartError(RuntimeError):
    """PX4 could not be started, or did not reach the expected state in time."""


def find_px4_binary(build_dir: str | os.PathLike[str] | None = None) -> Path:
    """``BUILD/bin/px4`` for ``build_dir`` (default ``$PX4_BUILD_DIR``).

    Raises:
        Px4NotFound: neither given, or the directory has no ``bin/px4`` or ``etc/``.
    """
    raw = build_dir if build_dir is not None else os.environ.get(ENV_BUILD_DIR)
    if not raw:
        raise Px4NotFound(
            f"no PX4 build directory: pass one or set ${ENV_BUILD_DIR} (a px4_sitl_default "
            f"build of PX4 v1.16.1; docs/PX4_SITL.md says how to build one)")
    b = Path(raw).expanduser()
    px4 = b / "bin" / "px4"
    if not (px4.is_file() and os.access(px4, os.X_OK)):
        raise Px4NotFound(f"{b}: no executable bin/px4 (not a PX4 SITL build directory, or the "
                          f"build has not finished)")
    if not (b / "etc" / "init.d-posix" / "rcS").is_file():
        raise Px4NotFound(f"{b}: no etc/init.d-posix/rcS (incomplete PX4 SITL build)")
    return px4


def udp_port_in_use(port: int) -> bool:
    """Whether a UDP port on this machine is already bound (PX4 binds 0.0.0.0:18570+N)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", port))
    except OSError:
        return True
    finally:
        s.close()
    return False


def px4_env(instance: int, params: Mapping[str, str] | None = None,
            model: str = "none_iris", base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment PX4 is started with: ``base`` (default ours) less any stale
    ``PX4_PARAM_*``/``PX4_SIM_*`` variables, plus ``PX4_SIM_MODEL``, ``HEADLESS=1`` and
    ``params`` (already ``PX4_PARAM_<NAME>`` keys, sitl/px4_params.py `px4_param_env`). A
    ``sihsim_*`` model (PX4's own SIH simulator, no external one) also gets
    ``PX4_SIMULATOR=sihsim``, as PX4's rcS wants for it."""
    env = {k: v for k, v in (os.environ if base is None else base).items()
           if not k.startswith(("PX4_PARAM_", "PX4_SIM", "PX4_SYS_AUTOSTART", "PX4_HOME"))}
    env["PX4_SIM_MODEL"] = model
    if model.startswith("sihsim"):
        env["PX4_SIMULATOR"] = "sihsim"
    env["HEADLESS"] = "1"
    for k, v in (params or {}).items():
        if not k.startswith("PX4_PARAM_"):
            raise ValueError(f"not a PX4_PARAM_ variable: {k!r}")
        env[k] = v
    return env


class Px4Sitl:
    """One PX4 SITL process.

    Args:
        build_dir: the px4_sitl_default build directory (default ``$PX4_BUILD_DIR``).
        instance: PX4 instance N (ports 4560+N, 18570+N, ...; system id N+1).
        workdir: its working directory (created; use a folder of your own, e.g. under the
            run's log folder).
        param_env: ``PX4_PARAM_*`` variables (sitl/px4_params.py `px4_param_env`).
        model: ``PX4_SIM_MODEL`` (default none_iris: external simulator on TCP;
            ``sihsim_quadx``: PX4's own SIH quadrotor).
        fresh: delete saved parameters, dataman and logs from ``workdir`` before starting.

    Raises:
        Px4NotFound: at `start`, when there is no build.
    """

    def __init__(self, build_dir: str | os.PathLike[str] | None = None, *, instance: int = 0,
                 workdir: str | os.PathLike[str], param_env: Mapping[str, str] | None = None,
                 model: str = "none_iris", fresh: bool = True) -> None:
        if not 0 <= instance <= 254:
            raise ValueError(f"PX4 instance must be 0..254, got {instance}")
        self.build_dir = build_dir
        self.instance = instance
        self.workdir = Path(workdir)
        self.param_env = dict(param_env or {})
        self.model = model
        self.fresh = fresh
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = self.workdir / "px4.log"
        self._log: object = None

    @property
    def gcs_port(self) -> int:
        """PX4's local UDP port of the ground-station link (it sends to 14550)."""
        return 18570 + self.instance

    @property
    def offboard_port(self) -> int:
        """PX4's local UDP port of the offboard/API link (it sends to 14540 + N)."""
        return 14580 + self.instance

    def start(self) -> Px4Sitl:
        """Spawn PX4 (its own process group). Raises Px4NotFound or Px4StartError."""
        px4 = find_px4_binary(self.build_dir)
        build = px4.parent.parent
        if udp_port_in_use(self.gcs_port):
            raise Px4StartError(f"UDP {self.gcs_port} is in use: PX4 instance {self.instance} "
                                f"seems to be running already")
        self.workdir.mkdir(parents=True, exist_ok=True)
        if self.fresh:
            for name in FRESH_FILES:
                p = self.workdir / name
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self._log = log
        try:
            self.proc = subprocess.Popen(
                [str(px4), "-d", "-i", str(self.instance), "-w", str(self.workdir.resolve()),
                 str(build / "etc")],
                cwd=self.workdir, env=px4_env(self.instance, self.param_env, self.model),
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True)
        except OSError as exc:
            log.close()
            raise Px4StartError(f"cannot start {px4}: {exc}") from None
        return self

    def output(self) -> str:
        """What PX4 has printed so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match[str]:
        """Wait until PX4's output matches ``pattern`` (a regex).

        Raises:
            Px4StartError: timeout, or PX4 exited first (with the tail of its output).
        """
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while True:
            m = rx.search(self.output())
            if m:
                return m
            if self.proc is None or self.proc.poll() is not None:
                raise Px4StartError(f"PX4 exited before printing {pattern!r}; last output:\n"
                                    + self.output()[-2000:])
            if time.monotonic() > deadline:
                raise Px4StartError(f"PX4 did not print {pattern!r} within {timeout_s:g} s; "
                                    f"last output:\n" + self.output()[-2000:])
            time.sleep(0.05)

    def command(self, *args: str, timeout_s: float = 10.0) -> str:
        """Run a PX4 shell command on this instance (``bin/px4-<cmd> --instance N args``, e.g.
        ``command("param", "show", "CA_ROTOR0_PX")``); returns its output.

        Raises:
            Px4StartError: the command failed or timed out.
        """
        px4 = find_px4_binary(self.build_dir)
        tool = px4.parent / f"px4-{args[0]}"
        try:
            r = subprocess.run([str(tool), "--instance", str(self.instance), *args[1:]],
                               capture_output=True, timeout=timeout_s, cwd=self.workdir)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise Px4StartError(f"px4-{args[0]}: {exc}") from None
        out = (r.stdout + r.stderr).decode(errors="replace")
        if r.returncode != 0:
            raise Px4StartError(f"px4-{args[0]} {' '.join(args[1:])} failed "
                                f"({r.returncode}): {out.strip()}")
        return out

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM PX4's process group (a clean shutdown), SIGKILL after ``timeout_s``; returns
        its exit status (None if it was never started)."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(5)
        log = self._log
        if log is not None:
            log.close()  # type: ignore[attr-defined]
            self._log = None
        return p.returncode

    def __enter__(self) -> Px4Sitl:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
