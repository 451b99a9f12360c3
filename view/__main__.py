"""``python -m view TLOG``: serve the view of a tlog (``--follow`` for one still being written).

Prints the page's address and serves until Ctrl-C. Exit codes: 0 stopped by Ctrl-C; 2 bad
arguments, an unreadable log or a port that cannot be bound.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from view.server import ViewError, ViewServer, serve_until_interrupted


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m view", description=__doc__.splitlines()[0])
    p.add_argument("tlog", type=Path, help="the tlog to show")
    p.add_argument("--follow", action="store_true",
                   help="follow the file as it grows (a flight in progress); default: replay")
    p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default: free)")
    p.add_argument("--rate-max-dps", type=float, default=None,
                   help="body-rate limit to draw, deg/s (default: ATT_RATE_MAX from the log)")
    args = p.parse_args(argv)
    try:
        server = ViewServer(args.tlog, follow=args.follow, port=args.port,
                            rate_max_dps=args.rate_max_dps).start()
    except ViewError as exc:
        print(f"view: {exc}", file=sys.stderr)
        return 2
    print(f"view: {server.url} (Ctrl-C stops)", file=sys.stderr, flush=True)
    try:
        serve_until_interrupted()
    except KeyboardInterrupt:
        print("view: stopped", file=sys.stderr)
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
