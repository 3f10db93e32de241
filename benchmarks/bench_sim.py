"""Benchmark of the sampled-data simulator against python-control, in one process.

Run: ``python benchmarks/bench_sim.py [--repeat N]``.

* servofunnel: a 15 s run of the full torsional bench at 2 kHz (online feedforward
  P_ffw5 + funnel P_fb6, encoder, velocity filter, delay, actuator lag, Coulomb friction
  with stick-slip, RK4 with 4 substeps) with a prebuilt :class:`Simulator` (the
  compiled sample map is reused; the first build is reported separately), and the same
  run through the Python ``step()`` path (the real-time loop's path);
* python-control: the same *linear* loop (reduced torsional model, no friction, ideal
  sensor, no delay) sampled at 2 kHz: ``c2d`` plant + discrete ``nlsys`` funnel
  controller with the feedforward as an input + ``input_output_response``.

The baseline simulates less physics than servofunnel does; the ratio is therefore a
lower bound on the speed-up for equal work. Peak memory is the process's max RSS.

Targets: <= 30 ms per run (500x faster than real time), >= 50x faster than
python-control, peak memory <= 200 MB.
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from servofunnel import (
    ExponentialFunnel,
    FunnelController,
    ServoConstraintFeedforward,
    TwoDOFController,
    paper_reference,
    torsional_oscillator,
    torsional_reduced_linear,
)
from servofunnel.sim.bench import torsional_bench
from servofunnel.sim.simulator import Simulator

RATE, DURATION = 2000.0, 15.0


def controller(ref):
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, 1.0 / RATE)
    fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
    return TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16)


class _PythonPath(TwoDOFController):
    def sample_block(self, dt):
        return None


def python_control_baseline(ref) -> tuple[float, float]:
    """Time python-control on the linear loop; return (seconds, max |e|)."""
    import control as ct

    lin = torsional_reduced_linear()
    dt = 1.0 / RATE
    plant_c = ct.ss(lin.A, lin.B, lin.C, lin.D)
    plant_d = ct.c2d(plant_c, dt, method="zoh")
    plant = ct.ss(
        plant_d.A, plant_d.B, plant_d.C, plant_d.D, dt, inputs="u", outputs="y", name="plant"
    )
    s, q, c = 5.0, 0.3, 0.3

    def updfcn(t, x, inp, params):
        return x

    def outfcn(t, x, inp, params):
        y, yref, uffw = inp
        psi = s * np.exp(-q * t) + c
        e = y - yref
        return np.array([uffw - psi**2 * e / (psi**2 - e**2)])

    ctrl = ct.nlsys(
        updfcn, outfcn, inputs=["y", "yref", "uffw"], outputs=["u"], states=0, dt=dt, name="ctrl"
    )
    loop = ct.interconnect(
        [plant, ctrl],
        inplist=["ctrl.yref", "ctrl.uffw"],
        outlist=["plant.y"],
        connections=[["plant.u", "ctrl.u"], ["ctrl.y", "plant.y"]],
    )
    t = np.arange(round(DURATION * RATE) + 1) / RATE
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, dt)
    uffw = ffw.table(t)[:, 0]
    yref = ref(t)[:, 0]
    t0 = time.perf_counter()
    resp = ct.input_output_response(loop, t, [yref, uffw])
    elapsed = time.perf_counter() - t0
    return elapsed, float(np.max(np.abs(resp.outputs - yref)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--skip-baseline", action="store_true")
    a = ap.parse_args()
    ref = paper_reference()
    bench = torsional_bench()

    t0 = time.perf_counter()
    sim = Simulator(bench, controller(ref), RATE)
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = sim.run(DURATION, seed=0)
    first = time.perf_counter() - t0
    times = []
    for k in range(a.repeat):
        t0 = time.perf_counter()
        res = sim.run(DURATION, seed=k)
        times.append(time.perf_counter() - t0)
    run = float(np.median(times))

    py_sim = Simulator(
        bench,
        _PythonPath(controller(ref).feedforward, controller(ref).feedback, f_act=0.08, f_fric=0.16),
        RATE,
    )
    t0 = time.perf_counter()
    res_py = py_sim.run(DURATION, seed=a.repeat - 1)
    py_run = time.perf_counter() - t0
    same = np.allclose(res.u, res_py.u, rtol=1e-9, atol=1e-12)

    print(f"servofunnel, 15 s at 2 kHz, full bench ({len(res.t)} samples, status {res.status})")
    print(f"  build (codegen + compile or cache hit) : {build * 1e3:9.1f} ms")
    print(f"  first run (includes solving the feedforward) : {first * 1e3:9.2f} ms")
    print(
        f"  run, compiled sample map (median of {a.repeat} seeds, feedforward table reused): "
        f"{run * 1e3:9.2f} ms = {DURATION / run:7.0f}x real time"
    )
    print(
        f"  run, Python step() path              : {py_run * 1e3:9.1f} ms "
        f"({py_run / run:.0f}x the compiled map; same result: {same})"
    )
    if not a.skip_baseline:
        base, err = python_control_baseline(ref)
        print("python-control 0.10, linear loop only (c2d + nlsys + input_output_response)")
        print(f"  run                                  : {base * 1e3:9.1f} ms (max |e| {err:.3g})")
        print(f"  ratio python-control / servofunnel   : {base / run:9.0f}x")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory (max RSS of this process)  : {rss:9.0f} MB")


if __name__ == "__main__":
    main()
