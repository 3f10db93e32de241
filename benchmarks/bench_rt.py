"""Benchmark of the real-time loop against a bare UDP ping-pong measured in the same run.

Run: ``python benchmarks/bench_rt.py [--seconds S] [--rates 1000 2000] [--cpu]
[--python-path]``.

For each rate, two measurements, one after the other, on 127.0.0.1:

* **baseline**: a bare ping-pong of two processes with the same process settings as the
  real loop (SCHED_FIFO where permitted, gc frozen): a "bench" that sends a 48-byte
  datagram at absolute deadlines ``T0 + k dt`` (sleep, then spin 100 us while receiving)
  and an "echo" that sends each one straight back. A sample *misses* when its echo arrives
  after the next deadline, the same criterion as a held sample of the real bench.
* **real**: ``servofunnel bench serve`` and ``servofunnel rt`` with the experiment
  ``combined_P6_2kHz`` at that rate and *online* feedforward (one Newton solve per sample
  inside the loop), ``--on-fault hold --hold-max 3600`` so that a funnel exit caused by held
  samples does not end the timing run. The controller handles nominal measurements in
  one C call (``servofunnel.rt.fastpath``); the table says which path ran (its ``cycle:``
  line). ``--python-path`` adds, per rate, the same run with the fast path off (the
  Python cycle, for the ratio measured in the same run).

Then the cost of message authentication (``--key-file``): one tag by each method tried
(``hmac.new().copy()``, one-shot ``hmac.digest``, precomputed pads, OpenSSL's ``HMAC()``
through ctypes), and per cycle on each side (the controller opens a measurement and seals a
command, the bench seals a measurement and opens a command) against the same cycle
unauthenticated, measured alternately in the same loop; median over 20,000 cycles in this
process (target: <= 2 us added per side). The controller's cycle is also measured as the
loop runs it: the C fast path's call on a nominal measurement, authenticated and not
(alternately, in the same loop). ``--auth-only`` runs only this part.

Printed per rate (and per ``--spin-us`` value given, each against the same baseline):
held (missed) samples of baseline and real and their ratio (target: real within 2x of the
baseline), the controller's missed deadlines, its compute time (median target <= 10 us;
*compute* runs from the return of the receive with the measurement to the moment the reply
is ready: parsing, the status bits, the safety layer and ``controller.step``; in the C fast
path also the packing and the tag of the command), its
receive-to-send time (to the return of ``sendto``, which on loopback includes waking the
bench), and the load average before and after (the machine is shared: the ratio, not the
absolute numbers, is what carries over).
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PKT = struct.Struct("<Qq32x")  # seq, send time: 48 bytes like a measurement with m = 1


def _setup():
    from servofunnel.rt.setup import RealtimeSetup

    s = RealtimeSetup()
    return s, s.apply()


def role_bench(rate: float, seconds: float) -> None:
    """Ping-pong 'bench': print the port, await the echo's hello, then send at deadlines."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    print(sock.getsockname()[1], flush=True)
    _, peer = sock.recvfrom(64)
    sock.setblocking(False)
    _, rep = _setup()
    dt = round(1e9 / rate)
    n = round(seconds * rate)
    back = np.full(n, -1, dtype=np.int64)
    spin = 100_000
    t0 = time.perf_counter_ns() + 10 * dt
    buf = bytearray(64)

    def drain():
        while True:
            try:
                sock.recv_into(buf)
            except BlockingIOError:
                return
            k, _ = PKT.unpack_from(buf)
            if k < n and back[k] < 0:
                back[k] = time.perf_counter_ns()

    for k in range(n):
        deadline = t0 + k * dt
        while True:
            rem = deadline - spin - time.perf_counter_ns()
            if rem <= 0 or not select.select([sock], [], [], rem * 1e-9)[0]:
                break
            drain()
        while time.perf_counter_ns() < deadline:
            drain()
        sock.sendto(PKT.pack(k, time.perf_counter_ns()), peer)
    time.sleep(0.05)
    drain()
    sock.sendto(b"end", peer)
    deadlines = t0 + (np.arange(n) + 1) * dt
    missed = int(np.sum((back < 0) | (back > deadlines)))
    print(f"{missed} {n} {'; '.join(rep)}", flush=True)


def role_echo(port: int) -> None:
    """Ping-pong 'echo': send every datagram straight back until 'end'."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    _setup()
    sock.send(b"hello")
    buf = bytearray(64)
    while True:
        try:
            nb = sock.recv_into(buf)
            if buf[:nb] == b"end":
                return
            sock.send(buf[:nb])
        except ConnectionRefusedError:  # the bench has gone: the run is over
            return


def baseline(rate: float, seconds: float, cpu: bool) -> tuple[int, int, str]:
    me = [sys.executable, __file__]
    b = subprocess.Popen(
        [*_taskset(0, cpu), *me, "--role", "bench", "--rate", str(rate), "--seconds", str(seconds)],
        stdout=subprocess.PIPE,
        text=True,
    )
    port = int(b.stdout.readline())
    e = subprocess.Popen([*_taskset(1, cpu), *me, "--role", "echo", "--port", str(port)])
    missed, n, rep = b.stdout.readline().split(" ", 2)
    b.wait(60)
    e.wait(60)
    return int(missed), int(n), rep.strip()


def _taskset(cpu_index: int, cpu: bool) -> list[str]:
    return ["taskset", "-c", str(cpu_index)] if cpu else []


# ``servofunnel rt`` with the fast path off (the Python cycle): the loop's fast cycle replaced
# by "none" before the command-line tool runs (the CLI has no option for it)
def real(
    rate: float,
    seconds: float,
    cpu: bool,
    tmp: Path,
    spin_us: float | None = None,
    python_path: bool = False,
) -> dict:
    from servofunnel.rt.log import load_log
    from servofunnel.rt.timing import summarize

    sets = [
        "--set",
        "controller.feedforward.mode=online",
        "--set",
        f"rate={rate}",
        "--set",
        f"duration={seconds}",
    ]
    exp = "combined_P6_2kHz"
    d = tmp / f"real-{rate:g}-{spin_us}-{python_path}"
    cli = [sys.executable, "-m", "servofunnel.cli.rt"]
    bench = subprocess.Popen(
        [
            *cli,
            "bench",
            "serve",
            exp,
            *sets,
            "--out",
            str(d / "bench"),
            "--watchdog",
            "1.0",
            *(["--cpu", "0"] if cpu else []),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    line = bench.stdout.readline()
    if not line.startswith("listening on"):
        raise SystemExit(f"bench did not start: {line}{bench.stdout.read()}")
    ctrl = subprocess.run(
        [
            *cli,
            "rt",
            *(["--no-fast-path"] if python_path else []),
            exp,
            *sets,
            "--bench",
            line.split()[-1],
            "--out",
            str(d / "ctrl"),
            "--on-fault",
            "hold",
            "--hold-max",
            "3600",
            *(["--cpu", "1"] if cpu else []),
            *(["--spin-us", str(spin_us)] if spin_us is not None else []),
        ],
        capture_output=True,
        text=True,
    )
    out_b, _ = bench.communicate()
    c, b = load_log(d / "ctrl"), load_log(d / "bench")
    comp = summarize(c["rt.compute_us"])
    setup = next((x for x in ctrl.stdout.splitlines() if x.startswith("scheduler")), "?")
    cycle = next((x for x in ctrl.stdout.splitlines() if x.startswith("cycle:")), "cycle: ?")
    return {
        "status": (c.status, b.status),
        "held": int(np.sum(b.held)),
        "n": len(b),
        "missed": int(np.sum(c["rt.missed"])),
        "n_ctrl": len(c),
        "compute": comp,
        "latency": summarize(c["rt.latency_us"]),
        "spin": "default" if spin_us is None else f"{spin_us:g}",
        "setup": setup,
        "cycle": cycle.split(":", 1)[1].split("(")[0].strip(),
        "rtt": summarize((b["rt.cmd_recv_ns"] - b["rt.send_ns"]) / 1e3),
        "out": ctrl.stdout + out_b,
    }


def _libcrypto():
    """The libcrypto that CPython's ``_hashlib`` links (the one the link's C tags use), with
    its one-shot ``HMAC()`` declared, or None."""
    import ctypes

    from servofunnel.rt.auth import _libcrypto_path

    path = _libcrypto_path()
    if path is None:
        return None
    lib = ctypes.CDLL(path)
    lib.EVP_sha256.restype = ctypes.c_void_p
    lib.HMAC.restype = ctypes.c_void_p
    lib.HMAC.argtypes = [
        ctypes.c_void_p,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_size_t,
        ctypes.c_char_p,
        ctypes.c_void_p,
    ]
    return lib


def _median_us(f, n: int) -> float:
    clock = time.perf_counter_ns
    t = np.empty(n)
    for i in range(n):
        t0 = clock()
        f()
        t[i] = clock() - t0
    return float(np.median(t)) / 1e3


def tag_variants(n: int = 20_000) -> dict[str, float]:
    """Median time (us) of one 16-byte tag over ``nonces + 48-byte message``, per method.

    All methods give the same tag (checked); ``servofunnel.rt.auth`` tags in C (libcrypto's
    SHA-256 from precomputed pads), or with the precomputed pads in hashlib as a fallback.
    """
    import hashlib
    import hmac

    from servofunnel.rt.auth import Auth

    key, pre, msg = os.urandom(32), os.urandom(32), bytes(48)
    run = hmac.new(key, pre, hashlib.sha256)

    def copy():
        h = run.copy()
        h.update(msg)
        return h.digest()[:16]

    def oneshot():
        return hmac.digest(key, pre + msg, "sha256")[:16]

    a = Auth(key)
    a.c_nonce, a.b_nonce = pre[:16], pre[16:]
    a._start_run()

    mbuf = bytearray(msg)

    def pads():
        return a._seal_py(msg)[48:]

    def c_call():
        return bytes(a.seal(mbuf)[48:])

    out = {
        "hmac.new().copy() per message": copy,
        "one-shot hmac.digest": oneshot,
        "precomputed pads + .copy() (servofunnel.rt.auth's hashlib fallback)": pads,
        f"servofunnel.rt.auth: {a.backend}, one call": c_call,
    }
    lib = _libcrypto()
    if lib is not None:
        import ctypes

        md, buf = lib.EVP_sha256(), ctypes.create_string_buffer(32)

        def openssl():
            m = pre + msg
            lib.HMAC(md, key, len(key), m, len(m), buf, None)
            return buf.raw[:16]

        out["OpenSSL HMAC() via ctypes"] = openssl
    ref = copy()
    for name, f in out.items():
        assert f() == ref, name
    return {name: _median_us(f, n) for name, f in out.items()}


def auth_cost(cycles: int = 20_000) -> dict[str, float]:
    """Per-cycle cost (median us) of each side with and without authentication.

    One cycle of the controller: receive a measurement (open its tag, parse it) and reply
    (pack the command, seal it); of the bench: pack and seal a measurement, open and parse a
    command. The unauthenticated cycle (parse and pack only) is the baseline, measured in
    the same loop, alternating with the authenticated one.
    """
    from servofunnel.rt import protocol as P
    from servofunnel.rt.auth import Auth

    key = os.urandom(32)
    c, b = Auth(key), Auth(key)
    h = bytearray(c.seal_hello(P.pack_hello(1, 2000.0)))
    b.open_hello(h, len(h))
    w = bytearray(b.seal_welcome(P.pack_welcome(1, 2000.0, 2)))
    c.open_reply(w, len(w), with_nonce=True)
    meas, cmd = P.MeasurementPacker(1), P.CommandPacker(1)
    y, ua, u_in = np.zeros(1), np.zeros(1), np.zeros(1)
    rx = bytearray(2048)
    clock = time.perf_counter_ns
    t = np.empty((4, cycles))
    for k in range(cycles):
        for auth in (False, True):
            t0 = clock()  # bench: y_k out
            mb = meas.pack(k, k * 5e-4, y, ua)
            data = b.seal(mb) if auth else mb  # unauthenticated: the buffer is sent
            t1 = clock()  # controller: y_k in, u_k out
            nb = len(data)
            rx[:nb] = data
            if auth:
                nb = c.open(rx, nb)
            P.parse_measurement(rx, nb, 1, y, ua)
            cb = cmd.pack(k, u_in)
            data = c.seal(cb) if auth else cb
            t2 = clock()  # bench: u_k in
            nb = len(data)
            rx[:nb] = data
            if auth:
                nb = b.open(rx, nb)
            P.parse_command(rx, nb, 1, u_in)
            t3 = clock()
            t[2 * auth, k], t[2 * auth + 1, k] = t2 - t1, (t1 - t0) + (t3 - t2)
    assert c.bad_tag == b.bad_tag == 0
    med = np.median(t, axis=1) / 1e3
    return {
        "controller": float(med[0]),
        "controller_auth": float(med[2]),
        "bench": float(med[1]),
        "bench_auth": float(med[3]),
    }


def fast_cycle_cost(cycles: int = 20_000) -> dict[str, float]:
    """The controller's cycle as the loop runs it (median us): the C fast path's one call
    on a nominal measurement, with and without authentication, alternately.

    The controller is the real run's (``combined_P6_2kHz``, online feedforward, 2 kHz); the
    loop's run has no socket (its endpoint records what is sent). Includes the ctypes call,
    the tag check, the parse, the fused step, the safety rules, the command and its tag,
    and the log row.
    """
    from servofunnel.experiments.build import build_controller, load_experiment
    from servofunnel.rt import protocol as P
    from servofunnel.rt.auth import Auth
    from servofunnel.rt.log import ChunkLog
    from servofunnel.rt.loop import LoopOptions, _columns, _Run

    class Recorder:
        buf = bytearray(2048)
        foreign = 0

        def send(self, data) -> bool:
            return True

    rate, dt = 2000.0, 5e-4
    sets = ["controller.feedforward.mode=online", f"rate={rate}", f"duration={cycles * dt + 1}"]
    cfg = load_experiment("combined_P6_2kHz", sets).config
    key = os.urandom(32)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for auth in (False, True):
            ctrl = build_controller(cfg)
            ctrl.reset(0.0, dt)
            ep = Recorder()
            ep.buf = bytearray(2048)
            log = ChunkLog(Path(tmp) / str(auth), _columns(ctrl)[0], chunk=1000)
            run = _Run(ep, ctrl, dt, cycles + 10, LoopOptions(key=key if auth else None), log)
            bench = None
            if auth:
                bench = Auth(key)
                h = bytearray(run.auth.seal_hello(P.pack_hello(1, rate)))
                bench.open_hello(h, len(h))
                w = bytearray(bench.seal_welcome(P.pack_welcome(1, rate, 2)))
                run.auth.open_reply(w, len(w), with_nonce=True)
            runs.append((run, ep, bench))
        assert all(r.fast is not None for r, _, _ in runs), "no fast path"
        mp = P.MeasurementPacker(1)
        clock = time.perf_counter_ns
        t = np.empty((2, cycles))
        for k in range(cycles):
            for j, (run, ep, bench) in enumerate(runs):
                y = float(run.ctrl.last["y_ref"][0])  # on the reference: inside the funnel
                data = mp.pack(k, k * dt, [y], [0.0])
                if bench is not None:
                    data = bench.seal(data)
                ep.buf[: len(data)] = data
                t0 = clock()
                run.handle(len(data), t0)
                t[j, k] = clock() - t0
        n_c = [r.fast.cycles for r, _, _ in runs]
    assert min(n_c) >= cycles - 1, n_c  # (the first measurement goes through Python)
    med = np.median(t[:, 1:], axis=1) / 1e3
    return {"plain": float(med[0]), "auth": float(med[1])}


def print_auth() -> None:
    """Print the tag methods' costs and the per-cycle cost on both sides."""
    print("\none 16-byte HMAC-SHA256 tag (median us):")
    for name, us in tag_variants().items():
        print(f"  {us:5.2f}  {name}")
    a = auth_cost()
    for side in ("controller", "bench"):
        added = a[side + "_auth"] - a[side]
        print(
            f"authentication per cycle, {side}: {a[side + '_auth']:.2f} us against "
            f"{a[side]:.2f} us unauthenticated: adds {added:.2f} us (median; target <= 2 us)"
        )
    f = fast_cycle_cost()
    print(
        f"controller cycle in the C fast path (open, parse, step, safety, command, seal, log "
        f"row, one call): {f['auth']:.2f} us authenticated against {f['plain']:.2f} us "
        f"unauthenticated: adds {f['auth'] - f['plain']:.2f} us (median; target <= 2 us)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="s per run (default 10)")
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 2000.0])
    ap.add_argument("--cpu", action="store_true", help="pin bench to CPU 0, the other to CPU 1")
    ap.add_argument(
        "--spin-us",
        type=float,
        nargs="+",
        default=[None],
        help="controller spin windows to compare (rt --spin-us; default: rt's default)",
    )
    ap.add_argument("--verbose", action="store_true", help="print both sides' full reports")
    ap.add_argument(
        "--python-path",
        action="store_true",
        help="also run each rate with the controller's fast path off (the Python cycle)",
    )
    ap.add_argument("--auth-only", action="store_true", help="only the authentication cost")
    ap.add_argument("--role", choices=("bench", "echo"), help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == "bench":
        return role_bench(a.rate, a.seconds)
    if a.role == "echo":
        return role_echo(a.port)
    if a.auth_only:
        print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        return print_auth()
    print(
        f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} "
        f"({os.cpu_count()} CPUs)"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rate in a.rates:
            bm, bn, brep = baseline(rate, a.seconds, a.cpu)
            print(f"{rate:g} Hz baseline: {bm} of {bn} missed ({100 * bm / bn:.2f} %); {brep}")
            for spin in a.spin_us:
                for py in (False, True) if a.python_path else (False,):
                    r = real(rate, a.seconds, a.cpu, Path(tmp), spin, python_path=py)
                    if a.verbose:
                        print(r["out"])
                    rows.append((rate, bm, bn, r))
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(
        "\n| rate | rt --spin-us | cycle | baseline missed | real held (bench) | ratio | "
        "controller missed | compute median / p99.9 (us) | receive-to-send median (us) | "
        "round trip median (us) | statuses |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for rate, bm, bn, r in rows:
        pb, pr = 100 * bm / bn, 100 * r["held"] / max(r["n"], 1)
        ratio = pr / pb if pb > 0 else float("inf") if pr > 0 else 1.0
        print(
            f"| {rate:g} Hz | {r['spin']} | {r['cycle']} | {pb:.2f} % | {pr:.2f} % | "
            f"{ratio:.2f}x (target <= 2) | "
            f"{100 * r['missed'] / max(r['n_ctrl'], 1):.2f} % | {r['compute']['median']:.1f} / "
            f"{r['compute']['p999']:.1f} (target median <= 10) | {r['latency']['median']:.1f} | "
            f"{r['rtt']['median']:.0f} | {r['status'][0]}, {r['status'][1]} |"
        )
    if a.python_path:
        fast = {(x[0], x[3]["spin"]): x[3] for x in rows if x[3]["cycle"] == "C fast path"}
        for rate, _, _, r in rows:
            f = fast.get((rate, r["spin"]))
            if r["cycle"] != "C fast path" and f is not None:
                print(
                    f"{rate:g} Hz: compute median Python path / C fast path = "
                    f"{r['compute']['median']:.1f} / {f['compute']['median']:.1f} us = "
                    f"{r['compute']['median'] / f['compute']['median']:.2f}x"
                )
    print(f"\nscheduling: {rows[0][3]['setup']}")
    print_auth()


if __name__ == "__main__":
    main()
