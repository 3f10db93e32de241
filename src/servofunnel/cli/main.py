"""Command-line interface: ``servofunnel COMMAND ...``.

Parses arguments, calls one application function, and maps every user error (bad
config, bad option, missing file, an output directory that cannot take a run) to one line
on stderr and exit status 2. No logic of its own lives here.

Exit status: 0 for a run that ended normally; the exit code of the run's status in
:mod:`servofunnel.sim.status` otherwise (1 for ``left_funnel``, ``newton_failed``,
``nonfinite``, ``diverged``, ...); 2 for a user error (nothing was simulated); 130 when
interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from servofunnel.errors import UserError

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, no usage dump
        print(f"servofunnel: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _gib(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of GiB, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0 GiB (or inf), got {text!r}")
    return value * 2**30


_MAX_MEMORY = dict(
    type=_gib,
    default=None,
    metavar="GIB",
    help="refuse runs whose memory estimate exceeds this (default 4 GiB; 'inf': no limit)",
)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="servofunnel", description="Funnel control with servo-constraint feedforward.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser(
        "run",
        help="run one experiment file on the simulated bench (exit 0: status ok, 1: the run "
        "ended otherwise, 2: bad input)",
    )
    r.add_argument("file", type=Path)
    r.add_argument(
        "--out",
        required=True,
        help="output directory: new, empty, or a previous run's (replaced atomically)",
    )
    r.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a field by dotted path, e.g. controller.feedback.funnel.c=0.4",
    )
    r.add_argument("--no-figure", action="store_true", help="skip the figure")
    r.add_argument("--max-memory", **_MAX_MEMORY)

    v = sub.add_parser("validate", help="check an experiment file and print the resolved config")
    v.add_argument("file", type=Path)
    v.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    v.add_argument("--quiet", action="store_true")
    v.add_argument("--max-memory", **_MAX_MEMORY)

    s = sub.add_parser("show", help="print status, events and metrics of a run directory")
    s.add_argument("dir", type=Path)

    rep = sub.add_parser("reproduce", help="reproduce the paper on the simulated bench")
    rep.add_argument("--out", type=Path, default=Path("out/paper"))
    rep.add_argument("--jobs", type=int, default=0, help="worker processes (0: all cores)")
    rep.add_argument(
        "--no-sensitivity", action="store_true", help="skip the bench sensitivity study"
    )

    d = sub.add_parser("demo", help="the main job: reproduce the paper into out/paper")
    d.add_argument("--out", type=Path, default=Path("out/paper"))

    ls = sub.add_parser("experiments", help="list the shipped experiment files")
    ls.add_argument("--copy", metavar="NAME", help="print one file, to copy and edit")

    from servofunnel.cli.rt import add_rt_commands
    from servofunnel.cli.studies import add_study_commands

    add_rt_commands(sub)
    add_study_commands(sub)
    from servofunnel.cli.identify import add_identify_command

    add_identify_command(sub)
    from servofunnel.cli.export import add_export_command

    add_export_command(sub)

    # calibrate: the calibration study of servofunnel.paper.calibration (issue 12)
    cal = sub.add_parser("calibrate", help="calibrate the twin to the paper's findings")
    cal.add_argument("study", help="study file or shipped name (calibration, calibration_tiny)")
    cal.add_argument("out", type=Path, help="output directory (resumed if it holds evaluations)")
    where = cal.add_mutually_exclusive_group()
    where.add_argument("--jobs", type=int, help="local worker processes (default 2)")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="a running Dask scheduler")

    def _cmd_calibrate(a) -> int:
        from servofunnel.paper.calibration import calibrate
        from servofunnel.studies.backends import ClusterError

        try:
            jobs = 2 if a.jobs is None else a.jobs
            return calibrate(a.study, a.out, jobs=jobs, scheduler=a.scheduler)
        except ClusterError as exc:  # finished batches are kept; one line, exit 1
            print(f"servofunnel: error: {exc}", file=sys.stderr)
            return 1

    cal.set_defaults(handler=_cmd_calibrate)
    return p


def _load(a):
    from servofunnel.experiments.build import DEFAULT_MAX_MEMORY, load_experiment

    limit = DEFAULT_MAX_MEMORY if a.max_memory is None else a.max_memory
    return load_experiment(a.file, a.overrides, max_memory=limit)


def _cmd_run(a) -> int:
    from servofunnel.experiments.build import run_experiment
    from servofunnel.sim.status import exit_code

    exp = _load(a)
    res = run_experiment(exp, a.out, figure=not a.no_figure)
    m = res.metrics()
    print(f"{exp.name}: status {res.status}, " + ", ".join(f"{k} {v:.6g}" for k, v in m.items()))
    for ev in res.events[:3]:
        print(f"event: {ev.kind} at t = {ev.t:.6g} s: {ev.message}")
    if len(res.events) > 3:
        print(f"... {len(res.events) - 3} more events (servofunnel show {a.out})")
    print(f"wrote {a.out}")
    return exit_code(res.status)


def _cmd_validate(a) -> int:
    from servofunnel.experiments.build import check_experiment, dump_experiment

    exp = _load(a)
    check_experiment(exp)
    if not a.quiet:
        print(dump_experiment(exp), end="")
    print(f"{a.file}: valid", file=sys.stderr)
    return 0


def _cmd_show(a) -> int:
    from servofunnel.experiments.build import show_run

    if (a.dir / "log").is_dir():  # a real-time run's chunked log (possibly killed)
        from servofunnel.rt.log import load_log
        from servofunnel.sim.files import remove_stale_temporaries
        from servofunnel.sim.results import ResultError

        remove_stale_temporaries(a.dir)
        try:
            res = load_log(a.dir)
        except (ResultError, OSError, KeyError, TypeError, ValueError) as exc:
            raise UserError(f"{a.dir}: unreadable real-time log ({exc})") from None
        print(f"run: {a.dir.name} (real-time log)\nstatus: {res.status}\nsamples: {len(res.t)}")
        for ev in res.events:
            print(f"event: {ev.kind} at t = {ev.t} s: {ev.message}")
        if len(res.t) > 1 and "u" in res and "e" in res:  # a bench's log has no error
            for k, v in res.metrics().items():
                print(f"{k}: {v:.6g}")
        elif len(res.t):
            print("signals: " + ", ".join(res.names))
        return 0
    print(show_run(a.dir), end="")
    return 0


def _cmd_reproduce(a) -> int:
    from servofunnel.paper.reproduce import reproduce

    reproduce(a.out, jobs=a.jobs, sensitivity=not a.no_sensitivity)
    return 0


def _cmd_experiments(a) -> int:
    from servofunnel.experiments.build import experiment_text, list_experiments

    if a.copy:
        print(experiment_text(a.copy), end="")
    else:
        for name, desc in list_experiments():
            print(f"{name:28s} {desc}")
    return 0


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings reach the user as one line each (no source location, no code line)."""
    print(f"servofunnel: warning: {message}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``servofunnel`` command.

    Parameters
    ----------
    argv : list of str, optional
        The command-line arguments without the program name; ``None`` reads ``sys.argv``.

    Returns
    -------
    int
        The exit code: 0 success, 1 a run that did not succeed, 2 bad input (one line on
        stderr), 130 interrupted, 141 the reader of stdout went away.
    """
    import warnings

    warnings.showwarning = _warning_line
    try:
        args = _parser().parse_args(argv)
    except KeyboardInterrupt:  # Ctrl-C while the sub-command modules load
        print("servofunnel: interrupted", file=sys.stderr)
        return 130

    handlers = {
        "run": _cmd_run,
        "validate": _cmd_validate,
        "show": _cmd_show,
        "reproduce": _cmd_reproduce,
        "demo": _cmd_reproduce,
        "experiments": _cmd_experiments,
    }
    from servofunnel.cli.rt import RT_HANDLERS

    handlers.update(RT_HANDLERS)
    if args.command == "demo":
        args.jobs, args.no_sensitivity = 0, False
    try:
        if getattr(args, "handler", None) is not None:  # sub-commands that carry their own
            rc = args.handler(args)
        else:
            rc = handlers[args.command](args)
        sys.stdout.flush()  # inside the try: a closed pipe is handled below
        return rc
    except UserError as exc:
        print(f"servofunnel: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"servofunnel: error: no such file: {exc.filename}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("servofunnel: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `servofunnel show DIR | head`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
