"""The ``servofunnel`` console command: load the package under a Ctrl-C guard.

Importing :mod:`servofunnel` loads CasADi and the core (about a second). A Ctrl-C in that
time would print a ``KeyboardInterrupt`` traceback from inside the import, before any of
the CLI's own handling runs; this launcher lives outside the package so that it can catch
it, print one line and exit 130, as the CLI does for a Ctrl-C later on.
"""

from __future__ import annotations

import sys

__all__ = ["main"]


def main() -> int:
    """Import the CLI and run it; a Ctrl-C while importing exits 130 with one line."""
    try:
        from servofunnel.cli.main import main as cli_main
    except KeyboardInterrupt:
        print("servofunnel: interrupted", file=sys.stderr)
        return 130
    return cli_main()


if __name__ == "__main__":  # pragma: no cover - `python src/servofunnel_launcher.py`
    raise SystemExit(main())
