"""Repeated runs on one Simulator reuse what depends only on the grid, and stay equal."""

from __future__ import annotations

import numpy as np

from servofunnel import ExponentialFunnel, FunnelController, paper_reference
from servofunnel.core.reference import CallableReference
from servofunnel.sim.bench import torsional_bench
from servofunnel.sim.simulator import Simulator


def test_reference_maximum_is_computed_once_per_grid():
    paper = paper_reference()
    calls = []

    def fn(t):
        calls.append(np.size(t))
        return paper(t)[:, 0] if np.ndim(t) else paper(t)[0]

    ref = CallableReference(fn, 1, vectorized=True)
    ctrl = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
    sim = Simulator(torsional_bench(), ctrl, 1000.0)
    runs = []
    per_run = []
    for duration in (0.5, 0.5, 0.3, 0.5):
        calls.clear()
        runs.append(sim.run(duration, seed=1))
        per_run.append(sum(1 for n in calls if n > 1))
    # first run on a grid: the simulator's maximum plus the controller's own columns;
    # a repeated grid: only the controller's columns; a new grid (0.3 s) evaluates again
    assert per_run[1] == per_run[0] - 1
    assert per_run[2] == per_run[0]
    assert per_run[3] == per_run[0]  # the cache holds the latest grid only
    np.testing.assert_array_equal(runs[0].u, runs[1].u)
    np.testing.assert_array_equal(runs[0].u, runs[3].u)
