"""The ``rt`` and ``bench serve`` processes: a port in use, SIGTERM and SIGKILL at any
moment, the port file, every timing option on the command line, ``show | head``.

Waits are event-driven (a line on stdout, a file appearing, a process ending); the only
bounds are generous timeouts for a loaded machine, never a timed assertion.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from servofunnel.rt.log import load_log
from tests.rt.rt_procs import EXP, start_bench, start_rt

CLI = [sys.executable, "-m", "servofunnel.cli.rt"]


def wait_for(pred, timeout=60.0, what="condition"):
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def gone(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def rows(d):
    try:
        return json.loads((d / "run.json").read_text())["n_samples"]
    except (OSError, ValueError, KeyError):
        return 0


@pytest.mark.parametrize("cmd", ["bench", "rt"])
def test_port_in_use_is_one_line_and_leaves_nothing(tmp_path, cmd):
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    if cmd == "bench":
        args = ["bench", "serve", EXP, "--listen", f"127.0.0.1:{port}"]
        opt = "--listen"
    else:
        args = ["rt", EXP, "--bench", "udp://127.0.0.1:9", "--bind", f"127.0.0.1:{port}"]
        opt = "--bind"
    p = subprocess.run(
        [*CLI, *args, "--out", str(tmp_path / "d")], capture_output=True, text=True, timeout=120
    )
    taken.close()
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and opt in lines[0] and "cannot bind" in lines[0], p.stderr
    assert not (tmp_path / "d").exists()


def test_port_file_names_the_chosen_port(tmp_path):
    pf = tmp_path / "port"
    bench, port = start_bench(tmp_path / "b", "--duration", "0.3", "--port-file", str(pf))
    assert pf.read_text().strip() == f"udp://127.0.0.1:{port}"
    ctrl = start_rt(tmp_path / "c", port, "--duration", "0.3")
    assert ctrl.wait(120) == 0 and bench.wait(120) == 0


@pytest.mark.parametrize(
    ("opt", "value", "name"),
    [
        ("--reply-timeout", "1.5", "--reply-timeout"),
        ("--hold-max", "0", "--hold-max"),
        ("--seq-window", "-1", "--seq-window"),
        ("--hello-interval", "nan", "--hello-interval"),
        ("--spin-us", "600", "--spin-us"),
        ("--fifo", "fast", "--fifo"),
    ],
)
def test_every_timing_option_is_on_the_command_line_and_checked(tmp_path, opt, value, name):
    p = subprocess.run(
        [*CLI, "rt", EXP, "--bench", "udp://127.0.0.1:9", "--out", str(tmp_path / "d"), opt, value],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and name in p.stderr, p.stderr
    assert not (tmp_path / "d").exists()


def _running_pair(tmp_path, *args):
    bench, port = start_bench(
        tmp_path / "b",
        "--duration",
        "30",
        "--watchdog",
        "0.1",
        "--after-trip",
        "0.1",
        "--chunk",
        "100",
        *args,
    )
    ctrl = start_rt(tmp_path / "c", port, "--duration", "30", "--chunk", "100")
    wait_for(
        lambda: rows(tmp_path / "c") >= 200 and rows(tmp_path / "b") >= 200,
        what="both logs to have two chunks",
    )
    return bench, ctrl


@pytest.mark.parametrize("victim", ["rt", "bench"])
def test_sigterm_closes_the_run_as_interrupted(tmp_path, victim):
    bench, ctrl = _running_pair(tmp_path)
    p, other = (ctrl, bench) if victim == "rt" else (bench, ctrl)
    p.send_signal(signal.SIGTERM)
    assert p.wait(60) == 130
    other.wait(60)
    d = tmp_path / ("c" if victim == "rt" else "b")
    res = load_log(d)
    assert res.status == "interrupted" and (d / "_COMPLETE").exists()
    assert any(e.kind == "interrupted" and "SIGTERM" in e.message for e in res.events)
    # `show` reads the closed directory back as interrupted, with the samples it holds (the
    # exit status 130 is the documented one: docs/rt-protocol.md section 8, sim.status)
    from servofunnel.sim.status import exit_code

    show = subprocess.run(
        [sys.executable, "-m", "servofunnel.cli", "show", str(d)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    text = show.stdout
    assert show.returncode == 0 and "status: interrupted\n" in text, show.stdout + show.stderr
    assert f"samples: {len(res)}\n" in text and len(res) >= 200
    assert exit_code("interrupted") == 130
    # the other side ends on its own, with a non-ok status that names the cause
    o = load_log(tmp_path / ("b" if victim == "rt" else "c"))
    assert o.status == ("controller_stop" if victim == "rt" else "ended_early"), o.events
    assert gone(bench.pid) and gone(ctrl.pid)


@pytest.mark.parametrize("victim", ["rt", "bench"])
def test_sigkill_leaves_no_process_and_an_incomplete_directory(tmp_path, victim):
    bench, ctrl = _running_pair(tmp_path)
    p, other = (ctrl, bench) if victim == "rt" else (bench, ctrl)
    p.kill()
    p.wait(60)
    assert other.wait(60) == 1  # the survivor notices: watchdog or bench timeout
    d = tmp_path / ("c" if victim == "rt" else "b")
    res = load_log(d)
    assert res.status == "incomplete" and not (d / "_COMPLETE").exists()
    assert json.loads((d / "run.json").read_text())["status"] == "running"
    assert len(res) >= 200 and len(res) % 100 == 0
    o = load_log(tmp_path / ("b" if victim == "rt" else "c"))
    assert o.status == ("watchdog" if victim == "rt" else "bench_timeout")
    assert gone(bench.pid) and gone(ctrl.pid)


def test_show_into_a_closed_pipe_has_no_traceback(tmp_path):
    bench, port = start_bench(tmp_path / "b", "--duration", "0.2")
    assert start_rt(tmp_path / "c", port, "--duration", "0.2").wait(120) == 0
    bench.wait(60)
    exe = os.path.join(os.path.dirname(sys.executable), "servofunnel")
    # the reader exits before show has imported anything: every write meets a closed pipe
    p = subprocess.run(
        f"{exe} show {tmp_path / 'c'} | true",
        shell=True,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.stderr == "", p.stderr
