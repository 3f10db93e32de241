"""Benchmark of the online controller step: feedforward + funnel, called from Python.

Run: ``python benchmarks/bench_controller.py [--calls N]``.

What the real-time loop calls once per sample: ``TwoDOFController.step(t, y)`` with the
online servo-constraint feedforward (one implicit-Euler Newton step in the compiled C
driver) and the funnel law (compiled kernel), combined as ``u = f_act u_ffw + f_fric +
u_fb``: one fused C call (``core/twodof.py``). Measured in the same run, interleaved in
rounds (so that load changes hit every row alike):

* the fused step (polynomial reference, the paper's);
* the same controller on the two-call path (the feedforward's step, then the law's);
* the feedforward as a lookup table (``FeedforwardTable``, scalar read-out);
* the online step with a sine reference (symbolic, compiled into both kernels);
* the funnel law alone (``FunnelController``) with the polynomial and the sine reference;
* the same step in plain numpy (the hand-written Newton step of ``bench_feedforward.py``
  plus the funnel law in numpy).

The measurement stays inside the funnel (the reference plus a small sine), as in a run.
Targets (issue 11): fused median <= 1.0 us and p99.9 <= 10 us at load < 1; table and
sine-reference steps within 1.5x of the polynomial online step. The load average is
printed with the numbers.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_feedforward import PlainNumpyStep

from servofunnel import (
    ExponentialFunnel,
    FunnelController,
    ServoConstraintFeedforward,
    TwoDOFController,
    paper_reference,
    torsional_oscillator,
)
from servofunnel.core.feedforward import FeedforwardTable
from servofunnel.core.reference import SineReference

DT = 1e-3
S, Q, C = 5.0, 0.3, 0.3


class PlainNumpyController:
    """Feedforward (plain numpy Newton) + funnel law in numpy, same arithmetic."""

    def __init__(self, ref):
        self.ref = ref
        self.ffw = PlainNumpyStep(ref, DT)

    def reset(self):
        self.ffw.reset()

    def step(self, t, y):
        u_ffw = self.ffw.step()
        psi = S * np.exp(-Q * t) + C
        e = y - self.ref(t)
        u_fb = -(psi**2) * e / (psi**2 - np.dot(e, e))
        return 0.08 * u_ffw + 0.16 + u_fb


def time_steps(ctrl, calls: int, meas: np.ndarray, period: int = 15_000) -> np.ndarray:
    """Per-call wall time (us) of ``ctrl.step(k dt, meas[k])``, reset every ``period``."""
    out = np.empty(calls)
    clock = time.perf_counter_ns
    done = 0
    while done < calls:
        ctrl.reset()
        for k in range(min(period, calls - done)):
            t = k * DT
            y = meas[k]
            t0 = clock()
            ctrl.step(t, y)
            out[done] = clock() - t0
            done += 1
    return out * 1e-3


class _Reset:
    """``reset()`` without arguments for a controller that takes ``(t0, dt)``."""

    def __init__(self, ctrl):
        self.ctrl = ctrl

    def reset(self):
        self.ctrl.reset(0.0, DT)

    def step(self, t, y):
        return self.ctrl.step(t, y)


def _twodof(ref, *, table=False, fused=True):
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, DT)
    if table:
        ffw = FeedforwardTable(ffw.solve(15.0))
    fb = FunnelController(ref, ExponentialFunnel(S, Q, C), on_boundary="saturate")
    c = TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16)
    if not fused:
        c._build_fused = lambda: None  # the two-call path
    return c


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=200_000)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    ref = paper_reference()
    sine = SineReference(0.5, 0.2, offset=0.5)
    tt = np.arange(15_000) * DT
    meas = {
        id(ref): [np.array([v]) for v in ref(tt)[:, 0] + 0.05 * np.sin(7.0 * tt)],
        id(sine): [np.array([v]) for v in sine(tt)[:, 0] + 0.05 * np.sin(7.0 * tt)],
    }
    fast = _twodof(ref)
    fast.reset(0.0, DT)
    assert fast._fused is not None, "the fused step did not build"
    plain = PlainNumpyController(ref)

    # same numbers first
    plain.reset()
    y = np.array([0.01])
    diff = max(abs(fast.step(k * DT, y)[0] - plain.step(k * DT, y)[0]) for k in range(2000))
    print(f"max |servofunnel - plain numpy| over 2 s: {diff:.2e}")
    two = _twodof(ref, fused=False)
    fast.reset(0.0, DT)
    two.reset(0.0, DT)
    same = all(
        fast.step(k * DT, meas[id(ref)][k])[0] == two.step(k * DT, meas[id(ref)][k])[0]
        for k in range(15_000)
    )
    print(f"fused step == two-call path, bit for bit over 15 s: {same}")

    cases = [
        ("TwoDOFController.step, fused (poly ref)", _Reset(fast), ref, a.calls),
        ("TwoDOFController.step, two-call path", _Reset(two), ref, a.calls),
        ("TwoDOFController.step, table ffw", _Reset(_twodof(ref, table=True)), ref, a.calls),
        ("TwoDOFController.step, fused, sine ref", _Reset(_twodof(sine)), sine, a.calls),
        (
            "FunnelController.step (poly ref)",
            _Reset(FunnelController(ref, ExponentialFunnel(S, Q, C), on_boundary="saturate")),
            ref,
            a.calls,
        ),
        (
            "FunnelController.step (sine ref)",
            _Reset(FunnelController(sine, ExponentialFunnel(S, Q, C), on_boundary="saturate")),
            sine,
            a.calls,
        ),
        ("plain numpy step", plain, ref, max(5_000, a.calls // 20)),
    ]
    samples: dict[str, list[np.ndarray]] = {name: [] for name, *_ in cases}
    per_round = max(1, a.rounds)
    for _ in range(per_round):
        for name, obj, r, n in cases:
            samples[name].append(time_steps(obj, max(1, n // per_round), meas[id(r)]))
    rows = []
    for name, *_ in cases:
        s_all = np.concatenate(samples[name])
        meds = [np.median(x) for x in samples[name]]
        rows.append((name, s_all.size, *np.percentile(s_all, [50, 99, 99.9]), min(meds), max(meds)))
    base = rows[0][2]
    load = os.getloadavg()
    print(
        f"\nload average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; {per_round} interleaved rounds"
    )
    print(
        f"{'':42s} {'calls':>8s} {'median':>9s} {'p99':>9s} {'p99.9':>9s} "
        f"{'round medians':>17s} {'ratio':>7s}"
    )
    for name, n, med, p99, p999, lo, hi in rows:
        print(
            f"{name:42s} {n:8d} {med:7.2f}us {p99:7.2f}us {p999:7.2f}us "
            f"{lo:7.2f}-{hi:5.2f}us {med / base:6.2f}x"
        )
    print("targets: fused median <= 1.0 us, p99.9 <= 10 us at load < 1; table and sine rows")
    print("         within 1.5x of the fused polynomial row")


if __name__ == "__main__":
    main()
