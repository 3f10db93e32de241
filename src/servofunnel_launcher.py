"""The ``servofunnel`` console command: load the package under a Ctrl-C guard.

Importing :mod:`servofunnel` loads CasADi and the core (about a second). A Ctrl-C in that
time would print a ``KeyboardInterrupt`` traceback from inside the import, before any of
the CLI's own handling runs; this launcher lives outside the package so that it can catch
it, print one line and exit 130, as the CLI does for a Ctrl-C later on.
"""

from __future__ import annotations

import signal
import sys

__all__ = ["main"]

_interrupted = False


def _on_sigint(signum: int, frame: object) -> None:
    """Record the Ctrl-C, then interrupt as Python's default handler does."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


def main() -> int:
    """Import the CLI and run it; a Ctrl-C while importing exits 130 with one line.

    A ``KeyboardInterrupt`` raised inside an extension module's import can reach us as
    another exception (numpy turns it into ``ImportError: PyCapsule_Import could not
    import module "datetime"``), or be swallowed; so the Ctrl-C is recorded by a handler
    and, once one came, whatever the import ended with is an interrupt.
    """
    previous = signal.signal(signal.SIGINT, _on_sigint)
    try:
        from servofunnel.cli.main import main as cli_main
    except BaseException:
        if not _interrupted:
            raise
        cli_main = None
    finally:
        signal.signal(signal.SIGINT, previous)
    if _interrupted or cli_main is None:
        print("servofunnel: interrupted", file=sys.stderr)
        return 130
    return cli_main()


if __name__ == "__main__":  # pragma: no cover - `python src/servofunnel_launcher.py`
    raise SystemExit(main())
