"""Benchmark of the sampled-data simulator against python-control, in one process.

Run: ``python benchmarks/bench_sim.py [--rounds N] [--skip-baseline]``.

* servofunnel, full bench: a 15 s run at 2 kHz (online feedforward P_ffw5 + funnel P_fb6,
  encoder, velocity filter, delay, actuator lag, Coulomb friction with stick-slip, RK4
  with 4 substeps) with a prebuilt :class:`Simulator` (the compiled sample map and the
  feedforward table are reused; the first build and run are reported separately);
* servofunnel, equal physics: the same loop with the physics python-control simulates
  (frictionless, ideal sensor, no delay, no saturation, no actuator lag, the funnel law
  with the feedforward as an input), still the nonlinear 2-DOF model with RK4
  substeps (the bench's sensor noise kept);
* the hand-written C loop of the same full bench (``c_baseline/bench_loop.c``, fed the
  simulator's feedforward table and noise; checked to equal the simulator in
  ``tests/sim/test_c_baseline.py``; like the simulator, it computes ``1/I1``, ``1/I2``
  and the friction solve's ``1/G`` once per run and multiplies in the loop), compiled
  with the kernels' flags and, if those hold ``-fno-tree-vectorize`` (the default), also
  without it (the hand-written loop is faster vectorized): the ratio is taken against
  the faster of the two; and the simulator's compiled loop alone (its one ctypes call
  inside ``run``);
* the same full-bench run through the Python ``step()`` path (the real-time loop's path);
* python-control 0.10: the *linear* loop (reduced torsional model, no friction, ideal
  sensor, no delay) sampled at 2 kHz: ``c2d`` plant + discrete ``nlsys`` funnel
  controller with the feedforward as an input + ``input_output_response``; imported
  before it is timed, the faster of two runs.
* a sweep over 20 rates (250-2000 Hz, 2 s each, the full bench with the funnel
  controller): one simulator rebound to each rate (``Simulator.rebind(rate=...)``), in an
  empty kernel cache; the number of libraries compiled is counted
  (:func:`servofunnel.core.kernels.compile_stats`), wall time includes the compiler.

Times are CPU time of this process (``time.process_time``: the machine is shared, wall
time includes other processes' turns), the two servofunnel rows interleaved in rounds;
each row prints the median and the spread (min-max of the round medians), with the load
average. Peak memory is the process's max RSS.

Targets (issue 11): a run within 1.5x of the C loop; full bench >= 250x faster than
python-control, equal physics >= 500x.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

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
from servofunnel.core import kernels
from servofunnel.core.kernels import cflags
from servofunnel.sim.bench import torsional_bench
from servofunnel.sim.simulator import Simulator

sys.path.insert(0, str(Path(__file__).parent))
from c_baseline.driver import compile_loop, exogenous, parameters, run_c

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


def equal_physics_bench():
    """The bench reduced to what the python-control baseline simulates."""
    return torsional_bench(Fc=0.0, Fs=0.0, sensor="ideal", delay=0, saturation=None, lag=None)


SWEEP_RATES = np.linspace(250.0, 2000.0, 20)  # the bench's 100 Hz filter needs > 200 Hz


def rate_sweep(ref) -> dict[str, float]:
    """A 20-rate sweep in an empty kernel cache: compilations counted, wall time (s)."""
    import tempfile

    def ctrl():
        fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
        return TwoDOFController(None, fb)

    saved_env, saved_loaded = os.environ.get("SERVOFUNNEL_CACHE"), kernels._loaded
    with tempfile.TemporaryDirectory(prefix="sf_sweep_") as d:
        os.environ["SERVOFUNNEL_CACHE"] = d
        kernels._loaded = {}  # nothing loaded in this process either: a build compiles
        try:
            n0 = kernels.compile_stats()["compiled"]
            w0 = time.perf_counter()
            sim = Simulator(torsional_bench(), ctrl(), SWEEP_RATES[0])
            first = time.perf_counter() - w0
            for rate in SWEEP_RATES:
                if sim.rebind(torsional_bench(), ctrl(), rate=float(rate)) is not None:
                    raise RuntimeError(f"rate sweep: no rebind to {rate} Hz")
                sim.run(2.0)
            wall = time.perf_counter() - w0
            compiled = kernels.compile_stats()["compiled"] - n0
        finally:
            kernels._loaded = saved_loaded
            if saved_env is None:
                os.environ.pop("SERVOFUNNEL_CACHE", None)
            else:
                os.environ["SERVOFUNNEL_CACHE"] = saved_env
    return {"compiled": compiled, "first": first, "wall": wall}


def _cpu(fn) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--per-round", type=int, default=3)
    ap.add_argument("--skip-baseline", action="store_true")
    a = ap.parse_args()
    ref = paper_reference()
    bench = torsional_bench()

    t0 = time.process_time()
    sim = Simulator(bench, controller(ref), RATE)
    build = time.process_time() - t0
    first = _cpu(lambda: sim.run(DURATION, seed=0))
    # a second simulator of the same structure (other values): the symbolic plant block
    # comes from the structural cache, the kernels from the kernel cache
    t0 = time.process_time()
    Simulator(torsional_bench(I1=0.15, Fc=1.5), controller(ref), RATE)
    build2 = time.process_time() - t0
    eq = Simulator(equal_physics_bench(), controller(ref), RATE)
    eq.run(DURATION, seed=0)

    # the hand-written C loop of the same physics, same flags, on the simulator's data;
    # also vectorized (faster for hand-written C, slower for generated code)
    c_loop = compile_loop()
    vec_flags = [f for f in cflags() if f != "-fno-tree-vectorize"]
    c_vec = compile_loop(vec_flags) if vec_flags != cflags() else None
    c_ctrl = controller(ref)
    c_par = parameters(bench, c_ctrl, RATE)
    c_exo = exogenous(c_ctrl, RATE, DURATION, 0)
    u_c, y_c = run_c(c_loop, c_par, c_exo)
    res0 = sim.run(DURATION, seed=0)
    c_dev = max(np.max(np.abs(u_c - res0.u)), np.max(np.abs(y_c - res0.y)))
    c_same_len = len(u_c) == len(res0.u)
    # the simulator's compiled loop alone (its one ctypes call), timed inside run()
    inner: list[float] = []
    run_c_sim = sim._run_c

    def timed(*args):
        t0 = time.process_time()
        out = run_c_sim(*args)
        inner.append(time.process_time() - t0)
        return out

    sim._run_c = timed

    rows = {"full": [], "equal": [], "c": [], "c_vec": [], "inner": []}
    seed = 0
    for _ in range(a.rounds):
        for key, s_ in (("full", sim), ("equal", eq)):
            ts = []
            for _ in range(a.per_round):
                seed += 1
                ts.append(_cpu(lambda s_=s_, k=seed: s_.run(DURATION, seed=k)))
            rows[key].append(ts)
            if key == "full":
                rows["inner"].append(inner[-a.per_round :])
        rows["c"].append([_cpu(lambda: run_c(c_loop, c_par, c_exo)) for _ in range(a.per_round)])
        if c_vec is not None:
            rows["c_vec"].append(
                [_cpu(lambda: run_c(c_vec, c_par, c_exo)) for _ in range(a.per_round)]
            )
    sim._run_c = run_c_sim
    res = sim.run(DURATION, seed=0)
    stats = {}
    for key, rr in rows.items():
        if not rr:
            continue
        flat = np.concatenate(rr)
        meds = [np.median(r) for r in rr]
        stats[key] = (float(np.median(flat)), min(meds), max(meds))

    py_sim = Simulator(
        bench,
        _PythonPath(controller(ref).feedforward, controller(ref).feedback, f_act=0.08, f_fric=0.16),
        RATE,
    )
    py_run = _cpu(lambda: py_sim.run(DURATION, seed=0))
    res_py = py_sim.run(DURATION, seed=0)
    same = np.allclose(res.u, res_py.u, rtol=1e-9, atol=1e-12)

    load = os.getloadavg()
    full, lo, hi = stats["full"]
    eqm, elo, ehi = stats["equal"]
    n_runs = a.rounds * a.per_round
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; CPU time of this process")
    print(f"servofunnel, 15 s at 2 kHz ({len(res.t)} samples, status {res.status})")
    print(f"  build (warm kernel cache)              : {build * 1e3:9.1f} ms")
    print(f"  build, same structure, other values    : {build2 * 1e3:9.1f} ms")
    print(f"  first run (solves the feedforward)     : {first * 1e3:9.2f} ms")
    print(
        f"  run, full bench ({n_runs:3d} runs)          : {full * 1e3:9.2f} ms "
        f"(round medians {lo * 1e3:.2f}-{hi * 1e3:.2f}) = {DURATION / full:6.0f}x real time"
    )
    print(
        f"  run, equal physics ({n_runs:3d} runs)       : {eqm * 1e3:9.2f} ms "
        f"(round medians {elo * 1e3:.2f}-{ehi * 1e3:.2f})"
    )
    print(
        f"  run, Python step() path                : {py_run * 1e3:9.1f} ms "
        f"({py_run / full:.0f}x the compiled map; same u to 1e-9: {same})"
    )
    cm, clo, chi = stats["c"]
    im, ilo, ihi = stats["inner"]
    print(f"hand-written C loop, same physics; max |u, y - simulator| {c_dev:.1e}, "
          f"same samples: {c_same_len}")  # fmt: skip
    print(
        f"  run, the kernels' flags                : {cm * 1e3:9.2f} ms "
        f"(round medians {clo * 1e3:.2f}-{chi * 1e3:.2f}): {' '.join(cflags())}"
    )
    if "c_vec" in stats:
        vm, vlo, vhi = stats["c_vec"]
        print(
            f"  run, vectorized                        : {vm * 1e3:9.2f} ms "
            f"(round medians {vlo * 1e3:.2f}-{vhi * 1e3:.2f}): {' '.join(vec_flags)}"
        )
        cm = min(cm, vm)
    print(f"  the faster of the two                  : {cm * 1e3:9.2f} ms")
    print(
        f"  simulator's compiled loop alone        : {im * 1e3:9.2f} ms "
        f"(round medians {ilo * 1e3:.2f}-{ihi * 1e3:.2f})"
    )
    print(f"  ratio simulator run / C loop           : {full / cm:9.2f}x (target <= 1.5x)")
    print(f"  ratio compiled loop / C loop           : {im / cm:9.2f}x")
    if not a.skip_baseline:
        # python-control imported first (about 1 s of CPU, which an earlier version of this
        # benchmark counted in the baseline's time); then two runs, the faster one counts
        import control  # noqa: F401

        out: list = []
        base = min(_cpu(lambda: out.append(python_control_baseline(ref))) for _ in range(2))
        err = out[-1][1]
        print("python-control 0.10, linear loop only (c2d + nlsys + input_output_response)")
        print(
            f"  run (faster of 2)                      : {base * 1e3:9.1f} ms (max |e| {err:.3g})"
        )
        print(f"  ratio python-control / full bench      : {base / full:9.0f}x (target >= 250x)")
        print(f"  ratio python-control / equal physics   : {base / eqm:9.0f}x (target >= 500x)")
    sw = rate_sweep(ref)
    n = len(SWEEP_RATES)
    print(f"rate sweep, {n} rates {SWEEP_RATES[0]:.0f}-{SWEEP_RATES[-1]:.0f} Hz, 2 s each, "
          "empty kernel cache (wall time, compiler included)")  # fmt: skip
    print(
        f"  now: one map rebound to each rate      : {sw['compiled']} compilation(s), "
        f"{sw['wall']:.2f} s (first build and compile {sw['first']:.2f} s)"
    )
    print(
        "  before (dt a constant in the code)     : one compilation per rate; not "
        f"reproducible with this code: about {n} x {sw['first']:.2f} s = {n * sw['first']:.1f} s"
    )
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory (max RSS of this process)    : {rss:9.0f} MB")


if __name__ == "__main__":
    main()
