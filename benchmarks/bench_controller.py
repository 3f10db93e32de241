"""Benchmark of the online controller step: feedforward + funnel, called from Python.

Run: ``python benchmarks/bench_controller.py [--calls N]``.

What the real-time loop calls once per sample: ``TwoDOFController.step(t, y)`` with the
online servo-constraint feedforward (one implicit-Euler Newton step in the compiled C
driver) and the funnel law (compiled kernel), combined as ``u = f_act u_ffw + f_fric +
u_fb``. The baseline, measured in the same run, is the same step in plain numpy (the
hand-written implicit-Euler Newton step of ``bench_feedforward.py`` plus the funnel law
in numpy). Targets: median <= 5 us, p99.9 <= 50 us.
"""

from __future__ import annotations

import argparse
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


def time_steps(ctrl, calls: int, period: int = 15_000) -> np.ndarray:
    out = np.empty(calls)
    clock = time.perf_counter_ns
    y = np.zeros(1)
    done = 0
    while done < calls:
        ctrl.reset()
        for k in range(min(period, calls - done)):
            t = k * DT
            t0 = clock()
            ctrl.step(t, y)
            out[done] = clock() - t0
            done += 1
    return out * 1e-3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=200_000)
    a = ap.parse_args()
    ref = paper_reference()
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, DT)
    fb = FunnelController(ref, ExponentialFunnel(S, Q, C), on_boundary="saturate")
    fast = TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16)
    fast.reset(0.0, DT)
    plain = PlainNumpyController(ref)

    class _Fast:
        def reset(self_inner):
            fast.reset(0.0, DT)

        def step(self_inner, t, y):
            return fast.step(t, y)

    # same numbers first
    _Fast().reset()
    plain.reset()
    y = np.array([0.01])
    diff = max(abs(fast.step(k * DT, y)[0] - plain.step(k * DT, y)[0]) for k in range(2000))
    print(f"max |servofunnel - plain numpy| over 2 s: {diff:.2e}")

    rows = []
    for name, obj, n in (
        ("TwoDOFController.step (compiled)", _Fast(), a.calls),
        ("plain numpy step", plain, max(20_000, a.calls // 10)),
    ):
        s = time_steps(obj, n)
        rows.append((name, n, *np.percentile(s, [50, 99, 99.9])))
    base = rows[0][2]
    print(f"\n{'':34s} {'calls':>8s} {'median':>9s} {'p99':>9s} {'p99.9':>9s} {'ratio':>7s}")
    for name, n, med, p99, p999 in rows:
        print(f"{name:34s} {n:8d} {med:7.2f}us {p99:7.2f}us {p999:7.2f}us {med / base:6.1f}x")
    print("targets: median <= 5 us, p99.9 <= 50 us")


if __name__ == "__main__":
    main()
