"""Reading the project's TOML input files (vehicles, scenarios, parameters, campaigns) with one
set of error messages: each names the file and what went wrong, never a traceback."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

PathLike = str | os.PathLike[str]


def read_toml(path: PathLike, error: type[Exception], kind: str = "file") -> dict[str, Any]:
    """The parsed TOML table of ``path``.

    Args:
        path: the file.
        error: the exception class to raise (one argument: the message).
        kind: what the file is, for the messages ("vehicle file", "scenario", ...).

    Raises:
        error: ``"<path>: <kind> not found"``, ``"<path>: cannot read <kind>: <reason>"``, or
            ``"<path>: not valid TOML: <reason>"`` (also for a file that is not UTF-8).
    """
    return parse_toml(read_file_bytes(path, error, kind), path, error)


def read_file_bytes(path: PathLike, error: type[Exception], kind: str = "file") -> bytes:
    """The bytes of ``path``; raises ``error`` as `read_toml` does for a missing or unreadable
    file."""
    p = Path(path)
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise error(f"{p}: {kind} not found") from None
    except OSError as exc:
        raise error(f"{p}: cannot read {kind}: {exc.strerror or exc}") from None


def parse_toml(raw: bytes, path: PathLike, error: type[Exception]) -> dict[str, Any]:
    """The TOML table in ``raw`` (read from ``path``, named in the message); raises ``error``
    as `read_toml` does for bad TOML or bytes that are not UTF-8."""
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{Path(path)}: not valid TOML: {exc}") from None
