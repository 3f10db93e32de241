"""The ``servofunnel study`` and ``servofunnel study-report`` commands.

:func:`add_study_commands` adds both sub-commands to the main parser; each sets
``handler`` on its namespace (``args.handler(args) -> exit status``). User errors
(:class:`~servofunnel.errors.UserError`, e.g. a bad study file) propagate to the main
CLI, which prints them as one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_study_commands", "cmd_study", "cmd_study_report", "main"]


def cmd_study(args: argparse.Namespace) -> int:
    """Run a study file into ``--out`` (only missing runs are computed).

    Parameters
    ----------
    args : argparse.Namespace
        ``file``, ``out``, ``scheduler``, ``workers``, ``batch_size``, ``quiet``.

    Returns
    -------
    int
        0 (failed runs are recorded in the results, not an exit status); 1 if the Dask
        scheduler was lost (one line; finished batches are kept).
    """
    from servofunnel.errors import UserError
    from servofunnel.studies.backends import ClusterError, check_scheduler_address
    from servofunnel.studies.execute import run_study

    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers: must be >= 1, got {args.workers}")
    if args.batch_size is not None and args.batch_size < 0:
        raise UserError(f"--batch-size: must be >= 0 (0: automatic), got {args.batch_size}")
    if args.scheduler is not None:
        try:
            check_scheduler_address(args.scheduler)
        except UserError as exc:
            raise UserError(f"--{exc}") from None
    try:
        s = run_study(args.file, args.out, scheduler=args.scheduler, workers=args.workers,
                      progress=None if args.quiet else sys.stderr, batch_size=args.batch_size)
    except ClusterError as exc:
        print(f"servofunnel: error: {exc}", file=sys.stderr)
        return 1
    for part in s.damaged:
        print(f"servofunnel: warning: {part}: damaged (unreadable), moved aside; its runs were "
              "computed again", file=sys.stderr)
    overhead = ""
    if s.computed and s.wall_time > 0:
        overhead = f", {s.computed / s.wall_time:.1f} runs/s"
    print(f"{s.directory}: {s.total} runs, {s.skipped} already done, {s.computed} computed "
          f"({s.failed} failed) in {s.batches} batches, {s.wall_time:.1f} s{overhead}")
    return 0


def cmd_study_report(args: argparse.Namespace) -> int:
    """Draw a study's figures and print its summary.

    Parameters
    ----------
    args : argparse.Namespace
        ``dir``.

    Returns
    -------
    int
        0.
    """
    from servofunnel.studies.report import study_report

    print(study_report(args.dir), end="")
    return 0


def add_study_commands(subparsers: Any) -> None:
    """Add ``study`` and ``study-report`` to the main parser's sub-parsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``parser.add_subparsers(...)``.
    """
    s = subparsers.add_parser("study", help="run a study (sweep / Monte-Carlo) into a directory")
    s.add_argument("file", type=Path, help="study TOML file or shipped study name")
    s.add_argument("--out", type=Path, required=True, help="study directory (resumable)")
    s.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on an existing Dask cluster instead of local processes")
    s.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: all cores)")
    s.add_argument("--batch-size", type=int, default=None,
                   help="runs per batch (default: the study's, or automatic)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(handler=cmd_study)

    r = subparsers.add_parser("study-report", help="figures and summary of a study directory")
    r.add_argument("dir", type=Path)
    r.set_defaults(handler=cmd_study_report)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like the main CLI
        print(f"servofunnel: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point with only the study commands (``python -m
    servofunnel.cli.studies study FILE --out DIR``), same error handling as
    ``servofunnel``: a user error is one line on stderr and exit status 2.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status.
    """
    from servofunnel.errors import UserError

    p = _Parser(prog="servofunnel")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    add_study_commands(sub)
    args = p.parse_args(argv)
    try:
        return args.handler(args)
    except UserError as exc:
        print(f"servofunnel: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("servofunnel: interrupted (finished batches are kept; run again to resume)",
              file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
