"""Read a tlog as it grows and feed a :class:`view.telemetry.TelemetryModel`.

The I/O shell around the pure model: :meth:`TlogFollower.poll` reads the bytes written since
the last call (nothing if the file does not exist yet) and feeds every complete record.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from view.telemetry import RecordSplitter, TelemetryModel


class TlogFollower:
    """Follows ``path`` into ``model``; ``lock`` (if given) is held while feeding."""

    def __init__(self, path: str | Path, model: TelemetryModel,
                 lock: threading.Lock | None = None) -> None:
        self.path = Path(path)
        self.model = model
        self.lock = lock or threading.Lock()
        self.offset = 0
        self._splitter = RecordSplitter()

    def poll(self) -> int:
        """Feed what was written since the last call; returns the records fed.

        Raises:
            FileNotFoundError: never (a missing file is read as empty, it may come).
            OSError: the file exists but cannot be read.
        """
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self.offset)
                data = fh.read()
        except FileNotFoundError:
            return 0
        if not data:
            return 0
        self.offset += len(data)
        now = time.monotonic()
        with self.lock:
            return self._splitter.feed_model(data, self.model, now)
