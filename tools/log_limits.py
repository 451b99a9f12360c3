"""A limit for the launcher's log folder, on PX4's model (``SDLOG_DIRS_MAX`` and the logger's
free-space rule, ``src/modules/logger/util.cpp`` in v1.16.1).

PX4 keeps at most ``SDLOG_DIRS_MAX`` log directories (0 = no count limit) and, whatever that
says, deletes the oldest logs at start while the card has less than 300 MB free (or a tenth of
its size if that is smaller). Here one run is one flight log (``*.tlog``, with the ``.asc``
CAN log of the same name beside it); before a run starts the launcher deletes the oldest runs
until at most ``max_runs`` remain (room for the new one included), their total is under
``max_mb``, and the disk keeps PX4's free-space minimum. Only files the launcher names
(``YYYY-MM-DD_HH-MM-SS_<prefix>*.tlog`` and their ``.asc``) are ever deleted.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

#: PX4 logger's minimum free space, bytes (reduced to a tenth of the disk on small disks)
MIN_FREE_BYTES = 300 * 1024 * 1024
_RUN_NAME = re.compile(r"^\d{4}-\d\d-\d\d_\d\d-\d\d-\d\d_[A-Za-z0-9_-]+\.tlog$")


@dataclass(frozen=True)
class LogLimits:
    """``max_runs``: runs kept, the new one included (0 = no count limit, as SDLOG_DIRS_MAX);
    ``max_mb``: total size of the kept runs, MB (0 = no size limit)."""

    max_runs: int = 100
    max_mb: float = 1000.0

    def __post_init__(self) -> None:
        if self.max_runs < 0:
            raise ValueError(f"--log-max-runs must be >= 0 (0 = no limit), got {self.max_runs}")
        if not self.max_mb >= 0:
            raise ValueError(f"--log-max-mb must be >= 0 (0 = no limit), got {self.max_mb}")


def _runs(folder: Path) -> list[tuple[Path, list[Path], int]]:
    """The runs in ``folder``, oldest first: (tlog, its files, total bytes)."""
    out = []
    for p in folder.iterdir() if folder.is_dir() else ():
        if not (p.is_file() and _RUN_NAME.match(p.name)):
            continue
        files = [p] + [q for q in (p.with_suffix(".asc"),) if q.is_file()]
        try:
            size = sum(f.stat().st_size for f in files)
            mtime = p.stat().st_mtime
        except OSError:
            continue
        out.append((mtime, p.name, p, files, size))
    out.sort(key=lambda r: (r[0], r[1]))
    return [(p, files, size) for _m, _n, p, files, size in out]


def enforce(folder: Path, limits: LogLimits) -> list[Path]:
    """Delete the oldest runs of ``folder`` until a new run fits the limits. Returns the
    deleted tlogs. A file that cannot be deleted is logged and skipped."""
    runs = _runs(folder)
    deleted: list[Path] = []

    def free_bytes() -> int:
        try:
            st = os.statvfs(folder)
        except OSError:
            return MIN_FREE_BYTES
        need = min(MIN_FREE_BYTES, st.f_blocks * st.f_frsize // 10)
        return st.f_bavail * st.f_frsize - need

    total = sum(size for _p, _f, size in runs)
    while runs:
        too_many = limits.max_runs > 0 and len(runs) + 1 > limits.max_runs
        too_big = limits.max_mb > 0 and total > limits.max_mb * 1e6
        if not (too_many or too_big or free_bytes() < 0):
            break
        tlog, files, size = runs.pop(0)
        for f in files:
            try:
                f.unlink()
            except OSError as exc:
                log.warning("cannot delete old log %s: %s", f, exc.strerror)
        total -= size
        deleted.append(tlog)
    return deleted
