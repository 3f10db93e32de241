"""Argument handling of ``servofunnel rt`` and ``servofunnel bench serve``.

The face (:mod:`servofunnel.cli.main`) wires these in with::

    from servofunnel.cli.rt import RT_HANDLERS, add_rt_commands
    add_rt_commands(sub)          # in _parser(), after the other sub-commands
    handlers.update(RT_HANDLERS)  # in main(), after the handlers dict

Exit status of ``rt`` and ``bench serve``: that of the run's status in
:mod:`servofunnel.sim.status` (0 for a normal end, 1 for a run ended by an event: bench
timeout, fault, watchdog trip, early end; 130 after Ctrl-C or SIGTERM, the run still
closed and saved); 2 for a user error (one line on stderr, nothing written). ``bench
check`` exits 0 when no rule failed and a session ran, 1 otherwise.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

__all__ = ["RT_HANDLERS", "add_experiment_arguments", "add_rt_commands", "cmd_bench", "cmd_rt"]


def add_experiment_arguments(p: argparse.ArgumentParser, out_help: str) -> None:
    """Add the arguments every command on one experiment takes: ``file``, ``--out``, ``--set``.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The sub-command's parser.
    out_help : str
        What ``--out`` names for this command (its help text).
    """
    p.add_argument("file", help="experiment file (path or shipped name)")
    p.add_argument("--out", type=Path, required=True, help=out_help)
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a field of the experiment by dotted path",
    )


def _common(p: argparse.ArgumentParser) -> None:
    add_experiment_arguments(p, "run directory for the log")
    p.add_argument("--duration", type=float, default=None, help="s (default: the experiment's)")
    p.add_argument("--cpu", type=int, default=None, help="pin the process to this CPU")
    p.add_argument(
        "--fifo",
        default="auto",
        metavar="PRIO|auto|off",
        help="SCHED_FIFO priority 1..99; auto (default): priority 50 where permitted, else "
        "the normal scheduler; off: leave the scheduler alone (what took effect is printed)",
    )
    p.add_argument("--no-gc-freeze", action="store_true", help="leave the garbage collector on")
    p.add_argument("--chunk", type=int, default=1000, help="rows per log chunk")
    p.add_argument(
        "--key-file",
        type=Path,
        default=None,
        help="pre-shared key (a file only its owner may read): authenticate every datagram "
        "with HMAC-SHA256 (both sides need the same key)",
    )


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
        "--exported",
        type=Path,
        default=None,
        metavar="DIR",
        help="run the exported C step of this package (servofunnel export) instead of the "
        "Python controller; its sampling period must be the experiment's",
    )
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
        "--hold-max",
        type=float,
        default=0.1,
        help="s a hold or zero policy may last before the run stops (default 0.1)",
    )
    r.add_argument(
        "--seq-window",
        type=float,
        default=0.1,
        help="largest accepted jump of a measurement's seq, in s of samples (default 0.1)",
    )
    r.add_argument(
        "--timeout", type=float, default=1.0, help="s without a measurement: end the run"
    )
    r.add_argument("--connect-timeout", type=float, default=10.0, help="s to wait for the bench")
    r.add_argument("--hello-interval", type=float, default=0.2, help="s between hellos")
    r.add_argument(
        "--reply-timeout",
        type=float,
        default=0.8,
        help="self-clocked: wait this fraction of a period after the deadline for the "
        "measurement (0..1, default 0.8)",
    )
    r.add_argument(
        "--spin-us",
        type=float,
        default=100.0,
        help="busy-wait before each deadline (self-clocked) or before each expected "
        "measurement (bench-clocked), us (< half the period)",
    )
    r.add_argument(
        "--no-fast-path",
        action="store_true",
        help="handle every measurement in Python (by default a nominal cycle is one C call; "
        "the summary's cycle line says which path ran)",
    )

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
    s.add_argument(
        "--spin-us",
        type=float,
        default=100.0,
        help="busy-wait before each deadline, us (< half the period; commands are received "
        "while spinning)",
    )
    s.add_argument(
        "--allow",
        action="append",
        default=[],
        metavar="HOST[:PORT]",
        help="accept a hello only from this controller address (repeatable; required when "
        "--listen is not a loopback address)",
    )
    s.add_argument(
        "--port-file",
        type=Path,
        default=None,
        help="also write the chosen udp://HOST:PORT to this file (atomically)",
    )

    c = bs.add_parser("check", help="conformance kit: drive a bench through the protocol's rules")
    c.add_argument("address", metavar="udp://HOST:PORT", help="the bench under test")
    c.add_argument(
        "--end",
        choices=("stop", "watchdog"),
        default="stop",
        help="end the session with a STOP (default) or by going silent (watchdog rules)",
    )
    c.add_argument("--samples", type=int, default=200, help="samples to drive (default 200)")
    c.add_argument("--timeout", type=float, default=2.0, help="s to wait for any expected reply")
    c.add_argument(
        "--key-file",
        type=Path,
        default=None,
        help="the bench's pre-shared key (a file only its owner may read): authenticate the "
        "session and check the authentication rules",
    )
    c.add_argument(
        "--denied-from",
        default=None,
        metavar="HOST",
        help="an address of this machine that the bench's --allow does not name (on "
        "loopback e.g. 127.0.0.2): check that its hellos are refused",
    )


def _setup(a: argparse.Namespace):
    from servofunnel.rt.setup import RealtimeSetup
    from servofunnel.rt.transport import RTRunError

    fifo = a.fifo
    if fifo == "off":
        fifo = None
    elif fifo != "auto":
        try:
            fifo = int(fifo)
        except ValueError:
            raise RTRunError(
                f"--fifo: must be a priority 1..99, auto or off, got {a.fifo!r}"
            ) from None
    return RealtimeSetup(cpu=a.cpu, fifo=fifo, freeze_gc=not a.no_gc_freeze)


def _key(a: argparse.Namespace) -> bytes | None:
    from servofunnel.rt.auth import load_key

    return load_key(a.key_file) if a.key_file is not None else None


def _allow(text: str) -> tuple[str, int | None]:
    from servofunnel.rt.transport import parse_udp_address, resolve_ipv4

    if ":" in text:
        host, port = parse_udp_address(text, name="--allow")
        return resolve_ipv4(host, name="--allow"), port
    return resolve_ipv4(text, name="--allow"), None


def _exit(status: str) -> int:
    from servofunnel.sim.status import exit_code

    return exit_code(status)


def _exported(directory: Path, rate: float):
    """The exported C controller of ``directory``, checked against the experiment's rate."""
    from servofunnel.errors import UserError
    from servofunnel.export.native import ExportedController, load_manifest

    dt = float(load_manifest(directory)["dt"])
    if abs(dt * rate - 1.0) > 1e-12:
        raise UserError(
            f"--exported {directory}: exported for a period of {dt:g} s, the experiment runs "
            f"at {rate:g} Hz (period {1.0 / rate:g} s); export it from the same experiment"
        )
    return ExportedController(directory)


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
        hold_max=a.hold_max,
        seq_window=a.seq_window,
        timeout=a.timeout,
        connect_timeout=a.connect_timeout,
        hello_interval=a.hello_interval,
        reply_timeout=a.reply_timeout,
        spin_us=a.spin_us,
        chunk=a.chunk,
        duration=a.duration,
        bind=bind,
        key=_key(a),
        fast_path=not a.no_fast_path,
    )
    ctrl = _exported(a.exported, exp.rate) if a.exported else build_controller(cfg)
    meta = {
        "name": exp.name,
        "config": cfg,
        "transient": list(cfg["transient"]),
        "stationary": list(cfg["stationary"]),
        "controller_code": str(a.exported) if a.exported else "python",
    }
    print(f"{exp.name}: controller at {exp.rate:g} Hz -> {a.bench}", flush=True)
    res, report = run_controller(
        ctrl, exp.rate, exp.duration, bench, a.out, opts=opts, setup=_setup(a), meta=meta
    )
    print(report, end="", flush=True)
    print(f"wrote {a.out}", flush=True)
    return _exit(res.status)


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
    if a.bench_command == "check":
        return cmd_check(a)
    from servofunnel.experiments.build import load_experiment
    from servofunnel.rt.server import serve
    from servofunnel.rt.transport import parse_udp_address
    from servofunnel.sim.files import atomic_write_text

    exp = load_experiment(a.file, a.overrides)
    listen = parse_udp_address(a.listen, name="--listen")

    def ready(addr):
        url = f"udp://{addr[0]}:{addr[1]}"
        if a.port_file is not None:
            a.port_file.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(a.port_file, url + "\n")
        print(f"listening on {url}", flush=True)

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
        allow=tuple(_allow(x) for x in a.allow),
        key=_key(a),
    )
    print(report, end="", flush=True)
    print(f"wrote {a.out}", flush=True)
    return _exit(res.status)


def cmd_check(a: argparse.Namespace) -> int:
    """Handle ``servofunnel bench check``.

    Parameters
    ----------
    a : argparse.Namespace
        Parsed arguments of the ``bench check`` sub-command.

    Returns
    -------
    int
        0 if no rule failed and a session ran (the ``welcome`` rule passed), 1 otherwise.
    """
    from servofunnel.rt.check import run_check
    from servofunnel.rt.transport import parse_udp_address

    addr = parse_udp_address(a.address, name="address")
    results = run_check(
        addr,
        end=a.end,
        samples=a.samples,
        timeout=a.timeout,
        key=_key(a),
        denied_from=a.denied_from,
    )
    for r in results:
        print(r.line(), flush=True)
    failed = sum(r.outcome == "FAIL" for r in results)
    skipped = sum(r.outcome == "SKIP" for r in results)
    ran = any(r.rule == "welcome" and r.outcome == "PASS" for r in results)
    print(
        f"{len(results) - failed - skipped} of {len(results)} rules passed, {failed} failed, "
        f"{skipped} skipped" + ("" if ran else "; no session ran (see the SKIP reasons)")
    )
    return 1 if failed or not ran else 0


def _terminable(handler):
    """Turn a SIGTERM that arrives before a run started into exit 130 and one line."""

    def run(a: argparse.Namespace) -> int:
        from servofunnel.rt.loop import Terminate

        try:
            return handler(a)
        except Terminate:
            print("servofunnel: terminated (SIGTERM) before the run started", file=sys.stderr)
            return 130

    run.__doc__ = handler.__doc__
    return run


RT_HANDLERS = {"rt": _terminable(cmd_rt), "bench": _terminable(cmd_bench)}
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
