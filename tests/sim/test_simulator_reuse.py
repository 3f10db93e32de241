"""Repeated runs on one Simulator reuse what depends only on the grid, and stay equal."""

from __future__ import annotations

import numpy as np

from servofunnel import ExponentialFunnel, FunnelController, paper_reference
from servofunnel.core.reference import CallableReference
from servofunnel.sim.bench import torsional_bench
from servofunnel.sim.simulator import Simulator


def test_reference_is_evaluated_once_per_run():
    """The divergence limit's ``max |y_ref|`` comes from the controller's own y_ref columns."""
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
    limits = []
    parameters = sim.parameters
    sim.parameters = lambda y_max: limits.append(y_max) or parameters(y_max)
    for duration in (0.5, 0.5, 0.3, 0.5):
        calls.clear()
        runs.append(sim.run(duration, seed=1))
        per_run.append(sum(1 for n in calls if n > 1))
    assert per_run == [1, 1, 1, 1]  # the controller's y_ref columns, nothing else
    for duration, y_max in zip((0.5, 0.5, 0.3, 0.5), limits, strict=True):
        assert y_max == np.max(np.abs(paper(np.arange(round(duration * 1000) + 1) / 1000.0)))
    np.testing.assert_array_equal(runs[0].u, runs[1].u)
    np.testing.assert_array_equal(runs[0].u, runs[3].u)
