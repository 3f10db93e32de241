"""Argument handling of ``servofunnel identify RUN... --params NAMES --out DIR``.

The face (:mod:`servofunnel.cli.main`) wires it in with ``add_identify_command(sub)``; the
sub-command carries its handler. Exit status: 0 for an unflagged result, 1 for a flagged
one (not converged, on a bound, not identifiable, failed verification: the reasons are
printed and in ``DIR/run.json``), 2 for bad input (one line on stderr).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["add_identify_command", "cmd_identify"]


def add_identify_command(subparsers: Any) -> None:
    """Add the ``identify`` sub-command to an argparse sub-parser set.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``.
    """
    p = subparsers.add_parser(
        "identify", help="fit the twin's bench values to recorded runs (run/rt dirs, CSV, .mat)"
    )
    p.add_argument("runs", nargs="+", type=Path, help="run directories or table files to fit")
    p.add_argument(
        "--params",
        required=True,
        help="comma-separated names: I1, I2, k, d, actuator.gain, actuator.lag, friction.Fc, "
        "friction.Fs, friction.vs, friction.viscous, delay",
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--validate", nargs="+", type=Path, default=[], help="runs for the cross-validation"
    )
    p.add_argument(
        "--bench", default=None, help="TOML file with a [bench] table: the known values"
    )
    p.add_argument("--init", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--bounds", action="append", default=[], metavar="NAME=LO:HI")
    p.add_argument(
        "--columns",
        action="append",
        default=[],
        metavar="ROLE=NAME",
        help="column names of table files for the roles t, u, y (default t, u, y)",
    )
    p.add_argument("--interval", type=int, default=200, help="samples per shooting interval")
    p.add_argument(
        "--smoothing",
        default="0.01,0.002",
        help="rad/s, friction smoothing stages (comma-separated, decreasing)",
    )
    p.add_argument(
        "--hessian",
        default="limited-memory",
        choices=("limited-memory", "exact", "gauss-newton"),
        help="IPOPT's Hessian (default: quasi-Newton from the exact gradients)",
    )
    p.add_argument("--no-figure", action="store_true", help="skip the figure")
    p.set_defaults(handler=cmd_identify)


def _columns(items: list[str]) -> dict[str, str]:
    from servofunnel.ident.params import IdentError

    out = {}
    for it in items:
        role, _, name = it.partition("=")
        if role not in ("t", "u", "y") or not name:
            raise IdentError(f"--columns: expected t=NAME, u=NAME or y=NAME, got {it!r}")
        out[role] = name
    return out


def cmd_identify(a: argparse.Namespace) -> int:
    """Run ``identify`` and print the estimates; 0 ok, 1 flagged.

    Parameters
    ----------
    a : argparse.Namespace
        The parsed arguments of the ``identify`` sub-command: the recorded ``runs``, the
        ``params`` to estimate, the ``validate`` runs, the ``bench`` file, ``init`` and
        ``bounds`` assignments, ``columns``, ``interval``, ``smoothing`` (comma-separated
        positive numbers), ``hessian``, the output directory ``out`` and ``no_figure``.

    Returns
    -------
    int
        0 when the identification status is ``"ok"``, 1 when it is flagged.
    """
    from servofunnel.ident import identify
    from servofunnel.ident.params import IdentError, parse_assignments, parse_bounds

    try:
        eps = tuple(float(x) for x in a.smoothing.split(","))
    except ValueError:
        raise IdentError(f"--smoothing: expected numbers, got {a.smoothing!r}") from None
    res = identify(
        a.runs,
        a.params,
        validate=a.validate,
        bench=a.bench,
        init=parse_assignments(a.init, "--init"),
        bounds=parse_bounds(a.bounds),
        columns=_columns(a.columns),
        interval=a.interval,
        smoothing=eps,
        hessian=a.hessian,
        out=a.out,
        figure=not a.no_figure,
    )
    for name, v in res.estimates.items():
        se = res.std_error.get(name)
        print(f"{name} = {v:.6g}" + (f" +- {se:.2g}" if se is not None else ""))
    for name, e in res.nrmse.items():
        print(f"NRMSE {name}: smooth fit {e['smooth']:.4g}, exact twin {e['exact']:.4g}")
    for name, e in res.cross_validation.items():
        print(f"cross-validation NRMSE {name}: {e['exact']:.4g}")
    for note in res.info["notes"]:
        print(f"note: {note}")
    for f in res.flags:
        print(f"flag: {f}")
    print(f"status {res.status}; wrote {a.out} (bench.toml, run.json)")
    return 0 if res.status == "ok" else 1
