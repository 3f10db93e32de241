"""Benchmark of the real-time loop: controller against the simulated bench over UDP.

Run: ``python benchmarks/bench_rt.py [--seconds S] [--rate HZ] [--cpu]``. Starts
``servofunnel bench serve`` and ``servofunnel rt`` as two processes on 127.0.0.1 with the
experiment ``combined_P6_2kHz`` switched to *online* feedforward (the hard case: one Newton
solve per sample inside the loop), runs ``S`` seconds (default 60) at ``HZ`` (default
2000), and prints the controller's and the bench's timing summaries (cyclictest-like:
min / median / p99 / p99.9 / max, histogram), the round trip and the missed deadlines.

Targets (controller compute time with online feedforward): median <= 10 us, p99.9 <= 100 us.

Reading the numbers. *compute* is ``controller.step`` plus the safety layer, measured
with ``perf_counter_ns`` around it. *latency* adds parsing the datagram and ``send``.
*lateness* at the controller is how much later than the earliest arrival pattern a
measurement arrived: the bench's wake-up jitter plus loopback delivery plus the
controller's own wake-up. A deadline is missed when the command for sample k is sent
after the ideal instant of sample k+1; the bench then holds the previous command (counted
as *held*). On a shared VM the wake-up latency of a sleeping process has a floor of tens
of microseconds and outliers of milliseconds (the hypervisor deschedules the vCPU), which
no user-space code can hide; with 2 vCPUs, the bench, the controller and anything else
running compete for them. Misses therefore come in bursts at those outliers, not from
the computation.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="run length in s (default 60)")
    ap.add_argument("--rate", type=float, default=2000.0, help="Hz (default 2000)")
    ap.add_argument("--cpu", action="store_true", help="pin bench to CPU 0, controller to CPU 1")
    ap.add_argument("--on-fault", default="hold", choices=("hold", "zero", "stop"),
                    help="controller fault policy (default hold: the benchmark measures timing, "
                         "so a funnel exit caused by held samples does not end it early)")
    a = ap.parse_args()
    from servofunnel.rt.log import load_log
    from servofunnel.rt.timing import summarize

    sets = ["--set", "controller.feedforward.mode=online", "--set", f"rate={a.rate}",
            "--set", f"duration={a.seconds}"]
    exp = "combined_P6_2kHz"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cb = ["--cpu", "0"] if a.cpu else []
        cc = ["--cpu", "1"] if a.cpu else []
        bench = subprocess.Popen([sys.executable, "-m", "servofunnel.cli.rt", "bench", "serve", exp,
                                  *sets, "--out", str(tmp / "bench"), "--watchdog", "1.0", *cb],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        line = bench.stdout.readline()
        if not line.startswith("listening on"):
            raise SystemExit(f"bench did not start: {line}{bench.stdout.read()}")
        port = int(line.rsplit(":", 1)[1])
        ctrl = subprocess.run([sys.executable, "-m", "servofunnel.cli.rt", "rt", exp, *sets,
                               "--bench", f"udp://127.0.0.1:{port}", "--out", str(tmp / "ctrl"),
                               "--on-fault", a.on_fault, *cc], capture_output=True, text=True)
        out_b, _ = bench.communicate()
        print(f"== controller (exit {ctrl.returncode}) ==\n{ctrl.stdout}{ctrl.stderr}")
        print(f"== bench (exit {bench.returncode}) ==\n{out_b}")
        c = load_log(tmp / "ctrl")
        b = load_log(tmp / "bench")
        comp = summarize(c["rt.compute_us"])
        rtt = summarize((b["rt.cmd_recv_ns"] - b["rt.send_ns"]) / 1e3)
        held = int(np.sum(b.held))
        print("== summary ==")
        print(f"samples {len(b)} at {a.rate:g} Hz, online feedforward, Newton iterations per step "
              f"median {np.median(c.newton_iters):g}")
        print(f"controller compute: median {comp['median']:.1f} us (target <= 10), "
              f"p99.9 {comp['p999']:.1f} us (target <= 100), max {comp['max']:.1f} us")
        print(f"round trip at the bench (measurement sent -> command received): median "
              f"{rtt['median']:.1f} us, p99.9 {rtt['p999']:.1f} us, max {rtt['max']:.1f} us")
        print(f"controller missed deadlines: {int(np.sum(c['rt.missed']))}; bench held samples "
              f"(command late or lost): {held} of {len(b)} ({100 * held / max(len(b), 1):.2f} %)")
        # where do misses come from: the bench waking late, or the reply taking long?
        late_b = (b["rt.start_ns"] - b.t * 1e9) / 1e3
        k = np.flatnonzero(b.held)
        if k.size:
            print(f"bench wake-up lateness at held samples: median {np.median(late_b[k]):.0f} us "
                  f"(all samples: median {np.median(late_b):.0f} us, p99.9 "
                  f"{np.percentile(late_b, 99.9):.0f} us)")


if __name__ == "__main__":
    main()
