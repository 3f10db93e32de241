"""Argument handling of ``servofunnel export``.

The face (:mod:`servofunnel.cli.main`) wires it in with ``add_export_command(sub)``; the
sub-command carries its own handler (``args.handler``). User errors (bad file, bad
option, a controller part that cannot be exported) are :class:`~servofunnel.errors.UserError`
and become one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from servofunnel.cli.rt import add_experiment_arguments

__all__ = ["add_export_command", "cmd_export"]


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0 (or inf), got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0 (or inf), got {text!r}")
    return v


def add_export_command(subparsers: Any) -> None:
    """Add the ``export`` sub-command to an argparse sub-parser set.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``.
    """
    e = subparsers.add_parser(
        "export", help="export an experiment's controller as a standalone C99 package (and FMUs)"
    )
    add_experiment_arguments(e, "directory of the C package")
    e.add_argument("--prefix", default="sfc", help="C symbol prefix (lower-case identifier)")
    e.add_argument("--u-max", type=_positive, default=math.inf, help="default command limit")
    e.add_argument("--du-max", type=_positive, default=math.inf, help="default rate limit per s")
    e.add_argument("--on-fault", choices=("hold", "zero", "stop"), default="stop")
    e.add_argument("--build", action="store_true", help="also compile it (strict flags) as a check")
    e.add_argument(
        "--fmu",
        action="store_true",
        help="also build FMI 2.0 and 3.0 co-simulation FMUs of the controller and the bench twin",
    )
    e.set_defaults(handler=cmd_export)


def cmd_export(a: argparse.Namespace) -> int:
    """Run ``servofunnel export`` (see :func:`add_export_command`).

    Parameters
    ----------
    a : argparse.Namespace
        The parsed arguments of the ``export`` sub-command: the experiment ``file`` and its
        ``overrides``, the output directory ``out``, the C symbol ``prefix``, the input
        limits ``u_max`` and ``du_max``, the ``on_fault`` policy and the ``build`` and
        ``fmu`` switches.

    Returns
    -------
    int
        The exit code, 0 once the package (and the requested library or FMUs) is written.
    """
    import time

    from servofunnel.experiments.build import build_controller, load_experiment
    from servofunnel.export import export_controller

    t0 = time.perf_counter()
    exp = load_experiment(a.file, a.overrides)
    ctrl = build_controller(exp.config)
    out = export_controller(
        ctrl,
        a.out,
        name=exp.name,
        prefix=a.prefix,
        dt=1.0 / exp.rate,
        u_max=a.u_max,
        du_max=a.du_max,
        on_fault=a.on_fault,
    )
    print(f"wrote {out} ({exp.name}, prefix {a.prefix})")
    if a.build:
        from servofunnel.export.native import compile_package

        lib = compile_package(out)
        print(f"compiled {lib}")
    if a.fmu:
        from servofunnel.export.fmu import build_fmus

        for path in build_fmus(exp, out, prefix=a.prefix):
            print(f"wrote {path}")
    print(f"took {time.perf_counter() - t0:.2f} s")
    return 0
