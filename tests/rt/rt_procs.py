"""Starting the real-time processes for the rt tests (shared by the e2e and fault tests)."""

from __future__ import annotations

import subprocess
import sys

EXP = "combined_P6_1kHz"


def start_bench(out, *args):
    """Start ``bench serve`` on a free port; return (process, port).

    Unless ``--watchdog`` is among ``args``, the bench's watchdog is 1 s rather than the
    product's 0.1 s: a shared test machine can stall a process for longer than 0.1 s, and a
    test that is not about the watchdog must not end by it."""
    if "--watchdog" not in args:
        args = (*args, "--watchdog", "1.0")
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "servofunnel.cli.rt",
            "bench",
            "serve",
            EXP,
            "--out",
            str(out),
            "--wait",
            "30",
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    line = p.stdout.readline()
    assert line.startswith("listening on udp://127.0.0.1:"), line
    return p, int(line.rsplit(":", 1)[1])


def start_rt(out, port, *args):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "servofunnel.cli.rt",
            "rt",
            EXP,
            "--bench",
            f"udp://127.0.0.1:{port}",
            "--out",
            str(out),
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
