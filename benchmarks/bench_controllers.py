"""Step time of the controllers beyond the paper next to the paper's funnel law.

Run: ``python benchmarks/bench_controllers.py [--calls N]``. For each controller,
``reset`` once, then ``N`` calls (default 200,000) of ``step(t_k, y_k)`` from Python on
the paper's reference with a measurement inside the funnel; prints median / p99 / p99.9
of the per-call time and the ratio of the median to the paper's ``FunnelController``
measured in the same run (the learning controller includes the online feedforward's
Newton step: compare it with the two-degree-of-freedom row). Timings are never asserted
in tests.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from servofunnel.core.feedback import (
    FunnelController,
    HigherOrderFunnelController,
    SampledFunnelController,
    paper_funnel,
)
from servofunnel.core.feedforward import LearningFeedforward, ServoConstraintFeedforward
from servofunnel.core.reference import paper_reference
from servofunnel.core.systems import torsional_oscillator
from servofunnel.core.twodof import TwoDOFController


def _time(ctrl, n: int, dt: float, meas) -> np.ndarray:
    ctrl.reset(0.0, dt)
    out = np.empty(n)
    clock = time.perf_counter_ns
    period = round(15.0 / dt)
    for k in range(n):
        if k and k % period == 0:
            ctrl.reset(0.0, dt)  # restart the reference (not timed separately: rare)
        t = (k % period) * dt
        y = meas[k % period]
        t0 = clock()
        ctrl.step(t, y)
        out[k] = clock() - t0
    return out * 1e-3  # us


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=200_000)
    n = ap.parse_args().calls
    dt = 1e-3
    ref = paper_reference()
    funnel = paper_funnel("P_fb6")
    t = np.arange(round(15.0 / dt)) * dt
    y = ref(t) + 0.1 * np.sin(7.0 * t)[:, None]
    y2 = np.column_stack([y[:, 0], ref(t, 1)[:, 0]])
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, dt)
    cases = [
        ("FunnelController (paper, r=1)", FunnelController(ref, funnel, on_boundary="saturate"), y),
        (
            "SampledFunnelController r=1",
            SampledFunnelController(ref, funnel, beta=0.5, on_boundary="saturate"),
            y,
        ),
        (
            "SampledFunnelController r=2 (observer)",
            SampledFunnelController(
                ref, funnel, beta=0.5, relative_degree=2, bandwidth=100.0, on_boundary="saturate"
            ),
            y,
        ),
        (
            "HigherOrderFunnelController r=1",
            HigherOrderFunnelController(ref, funnel, relative_degree=1, on_boundary="saturate"),
            y,
        ),
        (
            "HigherOrderFunnelController r=2 (observer)",
            HigherOrderFunnelController(
                ref, funnel, relative_degree=2, bandwidth=100.0, on_boundary="saturate"
            ),
            y,
        ),
        (
            "HigherOrderFunnelController r=2 (measured)",
            HigherOrderFunnelController(
                ref, funnel, relative_degree=2, derivatives="measured", on_boundary="saturate"
            ),
            y2,
        ),
        (
            "TwoDOFController (online ffw + paper fb), baseline",
            TwoDOFController(
                ffw, FunnelController(ref, funnel, on_boundary="saturate"), f_act=0.08
            ),
            y,
        ),
        (
            "LearningFeedforward (online ffw + paper fb + RLS)",
            LearningFeedforward(ffw, FunnelController(ref, funnel, on_boundary="saturate")),
            y,
        ),
    ]
    rows = []
    for name, ctrl, meas in cases:
        ts = _time(ctrl, n, dt, meas)
        rows.append((name, np.median(ts), np.percentile(ts, 99), np.percentile(ts, 99.9)))
    base = rows[0][1]
    print(f"step() from Python, {n} calls each, dt = {dt} s (times in us)")
    print(f"{'controller':52s} {'median':>8s} {'p99':>8s} {'p99.9':>8s} {'ratio':>7s}")
    for name, med, p99, p999 in rows:
        print(f"{name:52s} {med:8.2f} {p99:8.2f} {p999:8.2f} {med / base:7.2f}")


if __name__ == "__main__":
    main()
