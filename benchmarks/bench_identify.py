"""Benchmark of ``identify``: 6 parameters from a 20 s multisine at 1 kHz.

Run: ``python benchmarks/bench_identify.py [--params NAMES] [--smoothing 0.01,0.002]``.

A twin whose values differ from the preset records a 20 s open-loop torque multisine at
1 kHz (10,000 counts/rev encoder, noise, delay 2, lag); :func:`servofunnel.ident.identify`
fits six parameters (default ``I1, I2, k, d, friction.Fc, delay``, the gain known) from the
preset's values. Printed: wall and CPU time of the whole identification and of its parts
(problem build, solves per enumerated delay, statistics and verification), the load
average, the errors of the estimates, and the ratio to a baseline measured in the same
run: one simulation of the same 20 s record by the compiled simulator (how many
simulations an identification costs). Target: <= 60 s on the project's 2-core VM.
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

from servofunnel.core.reference import MultisineReference
from servofunnel.experiments.excitation import OpenLoopInput
from servofunnel.ident import Record, identify
from servofunnel.sim.bench import torsional_bench
from servofunnel.sim.simulator import Simulator

TRUE = {"I1": 0.15, "I2": 0.11, "k": 36.0, "d": 0.02, "Fc": 1.6, "gain": 11.0, "delay": 2}
KEY = {"friction.Fc": "Fc", "actuator.gain": "gain"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="I1,I2,k,d,friction.Fc,delay")
    ap.add_argument("--smoothing", default="0.01,0.002")
    a = ap.parse_args()
    bench = torsional_bench(**TRUE)
    sig = MultisineReference.schroeder(0.2, 30.0, 40, 0.08, period=20.0)
    sim = Simulator(bench, OpenLoopInput(sig), 1000.0)
    sims = []
    for _ in range(5):
        t0 = time.perf_counter()
        res = sim.run(20.0, seed=1)
        sims.append(time.perf_counter() - t0)
    base = float(np.median(sims))
    rec = Record("multisine", 1e-3, res.t, np.asarray(res["u"]), np.asarray(res["y"]))
    known = {"gain": TRUE["gain"]} if "actuator.gain" not in a.params else {"I1": TRUE["I1"]}
    if "delay" not in a.params:
        known["delay"] = TRUE["delay"]
    load0 = os.getloadavg()[0]
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0, c0 = time.perf_counter(), time.process_time()
    out = identify(
        [rec],
        a.params,
        bench=known,
        smoothing=tuple(float(x) for x in a.smoothing.split(",")),
        figure=False,
    )
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_children = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    solver = out.info["solver"]
    print(f"identify {a.params} from 20 s at 1 kHz ({rec.n} samples), status {out.status}")
    print(
        f"  wall {wall:.1f} s, CPU {cpu:.1f} s (+ {cpu_children:.1f} s in the C compiler), "
        f"load average {load0:.2f} -> {os.getloadavg()[0]:.2f}"
    )
    print(
        f"  build {solver['build_s']:.1f} s (first stage); solves per delay (s): "
        + ", ".join(f"d={d}: {t:.1f}" for d, t in solver["solve_s"].items())
    )
    print(f"  iterations per delay: {solver['iterations']}; stages: {solver['stages']}")
    print(
        f"  baseline: one 20 s simulation {base * 1e3:.1f} ms; "
        f"identify = {wall / base:.0f} simulations"
    )
    print(f"  target 60 s: {'met' if wall <= 60 else 'NOT met'} ({wall / 60:.2f} x the target)")
    for name, v in out.estimates.items():
        t = TRUE[KEY.get(name, name)]
        err = 100 * (v - t) / t
        print(f"  {name:14s} {v:10.6g}  true {t:<8g} error {err:+.3f} %")


if __name__ == "__main__":
    main()
