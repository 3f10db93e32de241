"""Argument handling of ``servofunnel rt`` and ``servofunnel bench serve``.

The face (:mod:`servofunnel.cli.main`) wires these in with::

    from servofunnel.rt.rt.cli import RT_HANDLERS, add_rt_commands
    add_rt_commands(sub)          # in _parser(), after the other sub-commands
    handlers.update(RT_HANDLERS)  # in main(), after the handlers dict

Exit status of both commands: 0 for a run that ended normally, 1 for a run ended by an
event (bench timeout, fault with policy ``stop``, watchdog trip), 2 for a user error
(printed by the face), 130 after Ctrl-C (the run is still closed and saved).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

__all__ = ["RT_HANDLERS", "add_rt_commands", "cmd_bench", "cmd_rt"]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="experiment file (path or shipped name)")
    p.add_argument("--out", type=Path, required=True, help="run directory for the log")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a field of the experiment by dotted path",
    )
    p.add_argument("--duration", type=float, default=None, help="s (default: the experiment's)")
    p.add_argument("--cpu", type=int, default=None, help="pin the process to this CPU")
    p.add_argument(
        "--fifo",
        type=int,
        default=None,
        metavar="PRIO",
        help="SCHED_FIFO priority 1..99 where permitted (else reported, run continues)",
    )
    p.add_argument("--no-gc-freeze", action="store_true", help="leave the garbage collector on")
    p.add_argument(
        "--spin-us",
        type=float,
        default=100.0,
        help="busy-wait before each deadline, us (< half the period)",
    )
    p.add_argument("--chunk", type=int, default=1000, help="rows per log chunk")


def add_rt_commands(subparsers: Any) -> None:
    """Add the ``rt`` and ``bench`` sub-commands to an argparse sub-parser set.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``ArgumentParser.add_subparsers``; its ``dest`` must be ``"command"``.
    """
    r = subparsers.add_parser("rt", help="run an experiment's controller against a bench over UDP")
    _common(r)
    r.add_argument("--bench", required=True, metavar="udp://HOST:PORT", help="the bench's address")
    r.add_argument("--bind", default=None, metavar="HOST:PORT", help="local address (default: any)")
    r.add_argument(
        "--self-clocked",
        action="store_true",
        help="keep the period here (absolute deadlines) and request measurements",
    )
    r.add_argument(
        "--u-max",
        type=float,
        default=None,
        help="command limit, input units (default: bench.saturation of the experiment)",
    )
    r.add_argument(
        "--du-max", type=float, default=math.inf, help="rate limit, units/s (default: none)"
    )
    r.add_argument(
        "--on-fault",
        choices=("hold", "zero", "stop"),
        default="stop",
        help="policy on a non-finite measurement, Newton failure or funnel exit",
    )
    r.add_argument(
        "--timeout", type=float, default=1.0, help="s without a measurement: end the run"
    )
    r.add_argument("--connect-timeout", type=float, default=10.0, help="s to wait for the bench")

    b = subparsers.add_parser("bench", help="simulated bench")
    bs = b.add_subparsers(dest="bench_command", required=True, parser_class=type(b))
    s = bs.add_parser("serve", help="serve the experiment's digital twin over UDP in real time")
    _common(s)
    s.add_argument(
        "--listen",
        default="127.0.0.1:0",
        metavar="HOST:PORT",
        help="address to bind (port 0: a free port, printed on stdout)",
    )
    s.add_argument("--watchdog", type=float, default=0.1, help="s without a valid command: trip")
    s.add_argument("--after-trip", type=float, default=0.5, help="s recorded after a trip")
    s.add_argument(
        "--polled", action="store_true", help="answer requests (self-clocked controller)"
    )
    s.add_argument("--wait", type=float, default=60.0, help="s to wait for the controller's hello")
    s.add_argument("--seed", type=int, default=None, help="noise seed (default: the experiment's)")


def _setup(a: argparse.Namespace):
    from servofunnel.rt.loop import RealtimeSetup

    return RealtimeSetup(cpu=a.cpu, fifo=a.fifo, freeze_gc=not a.no_gc_freeze)


def cmd_rt(a: argparse.Namespace) -> int:
    """Handle ``servofunnel rt``.

    Parameters
    ----------
    a : argparse.Namespace
        Parsed arguments of the ``rt`` sub-command.

    Returns
    -------
    int
        Exit status.
    """
    from servofunnel.experiments.build import build_controller, load_experiment
    from servofunnel.rt.loop import LoopOptions, parse_udp_address, run_controller

    exp = load_experiment(a.file, a.overrides)
    cfg = exp.config
    bench = parse_udp_address(a.bench)
    bind = parse_udp_address(a.bind, name="--bind") if a.bind else None
    u_max = a.u_max if a.u_max is not None else float(cfg["bench"]["saturation"])
    opts = LoopOptions(
        self_clocked=a.self_clocked,
        u_max=u_max,
        du_max=a.du_max,
        on_fault=a.on_fault,
        timeout=a.timeout,
        connect_timeout=a.connect_timeout,
        spin_us=a.spin_us,
        chunk=a.chunk,
        duration=a.duration,
        bind=bind,
    )
    ctrl = build_controller(cfg)
    meta = {
        "name": exp.name,
        "config": cfg,
        "transient": list(cfg["transient"]),
        "stationary": list(cfg["stationary"]),
    }
    print(f"{exp.name}: controller at {exp.rate:g} Hz -> {a.bench}", flush=True)
    res, report = run_controller(
        ctrl, exp.rate, exp.duration, bench, a.out, opts=opts, setup=_setup(a), meta=meta
    )
    print(report, end="", flush=True)
    print(f"wrote {a.out}", flush=True)
    if res.status == "interrupted":
        return 130
    return 0 if res.status == "ok" else 1


def cmd_bench(a: argparse.Namespace) -> int:
    """Handle ``servofunnel bench serve``.

    Parameters
    ----------
    a : argparse.Namespace
        Parsed arguments of the ``bench serve`` sub-command.

    Returns
    -------
    int
        Exit status.
    """
    from servofunnel.experiments.build import load_experiment
    from servofunnel.rt.loop import parse_udp_address
    from servofunnel.rt.server import serve

    exp = load_experiment(a.file, a.overrides)
    listen = parse_udp_address(a.listen, name="--listen")

    def ready(addr):
        print(f"listening on udp://{addr[0]}:{addr[1]}", flush=True)

    res, report = serve(
        exp,
        a.out,
        listen=listen,
        duration=a.duration,
        watchdog=a.watchdog,
        after_trip=a.after_trip,
        polled=a.polled,
        spin_us=a.spin_us,
        wait=a.wait,
        seed=a.seed,
        setup=_setup(a),
        chunk=a.chunk,
        ready=ready,
    )
    print(report, end="", flush=True)
    print(f"wrote {a.out}", flush=True)
    if res.status == "interrupted":
        return 130
    return 0 if res.status in ("ok", "controller_stop") else 1


RT_HANDLERS = {"rt": cmd_rt, "bench": cmd_bench}
"""Command name -> handler, for the face's dispatch table."""


def main(argv: list[str] | None = None) -> int:
    """Run one of the two commands without the face (``python -m servofunnel.cli.rt``).

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status (2 with one line on stderr for a user error).
    """
    from servofunnel.errors import UserError

    p = argparse.ArgumentParser(prog="servofunnel")
    sub = p.add_subparsers(dest="command", required=True)
    add_rt_commands(sub)
    a = p.parse_args(argv)
    try:
        return RT_HANDLERS[a.command](a)
    except UserError as exc:
        print(f"servofunnel: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
