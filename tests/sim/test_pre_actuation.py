"""Pre-actuation (issue 15): a run that starts at ``-T_pre`` with the reference at rest."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core.feedforward import FeedforwardTable, FeedforwardTrajectory
from servofunnel.core.reference import PolynomialTransition
from servofunnel.core.twodof import TwoDOFController
from servofunnel.sim.bench.presets import torsional_bench
from servofunnel.sim.metrics import paper_metrics
from servofunnel.sim.simulator import Simulator

DT = 1e-3
REF = PolynomialTransition(0.0, 1.0, 0.0, 1.0)


def _table(t_first: float, t_last: float) -> FeedforwardTable:
    t = np.arange(round((t_last - t_first) / DT)) * DT + t_first
    u = (0.05 * np.sin(7.0 * (t - t_first)) + 0.01)[:, None]
    u[0] = 0.37  # a first entry that cannot be mistaken for another
    n = t.size
    traj = FeedforwardTrajectory(
        t=t, u=u, q=np.zeros((n, 2)), v=np.zeros((n, 2)), iterations=np.zeros(n, int),
        residual=np.zeros(n), converged=np.ones(n, bool), method="euler", dt=DT,
        formulation="test",
    )  # fmt: skip
    return FeedforwardTable(traj)


def _bench():
    return torsional_bench(sensor="ideal", Fc=0.0, delay=0, lag=None, noise_std=0.0)


@pytest.mark.parametrize("backend", ["auto", "python"])
def test_run_starts_at_minus_t_pre_and_applies_the_table_from_its_first_entry(backend):
    table = _table(-0.25, 2.0)
    ctrl = TwoDOFController(table, reference=REF)
    sim = Simulator(_bench(), ctrl, 1.0 / DT, backend=backend)
    res = sim.run(1.5, t_pre=0.25)
    base = Simulator(_bench(), ctrl, 1.0 / DT, backend=backend).run(1.5)
    assert res.status == "ok"
    assert res.t[0] == pytest.approx(-0.25, abs=1e-12) and res.t[-1] == pytest.approx(1.5)
    assert len(res.t) == 250 + len(base.t)
    np.testing.assert_allclose(np.diff(res.t), DT, rtol=1e-9)
    pre = res.t < 0
    assert np.all(res.signals["y_ref"][pre] == 0.0)  # the reference at rest before t0
    u_ffw = res.signals["u_ffw"].reshape(-1)
    assert u_ffw[0] == 0.37  # the table's first entry, at the run's first sample
    np.testing.assert_allclose(u_ffw, table(res.t)[:, 0], rtol=0, atol=1e-15)
    # the plant was driven before t0: at t = 0 it is no longer at rest
    assert np.abs(res.signals["v"][np.searchsorted(res.t, 0.0)]).max() > 1e-3
    # metric windows unchanged, and computed from t = 0 on
    assert res.meta["transient"] == base.meta["transient"]
    assert res.meta["stationary"] == base.meta["stationary"]
    assert res.meta["t_pre"] == pytest.approx(0.25) and base.meta["t_pre"] == 0.0
    post = ~pre
    expect = paper_metrics(
        res.t[post],
        res.signals["u"][post],
        res.signals["e"][post],
        tuple(res.meta["transient"]),
        tuple(res.meta["stationary"]),
    )
    assert res.metrics() == pytest.approx(expect)


def test_t_pre_rounds_up_to_whole_samples_and_bad_values_are_one_line():
    ctrl = TwoDOFController(_table(-0.1, 1.0), reference=REF)
    sim = Simulator(_bench(), ctrl, 1.0 / DT)
    assert sim.run(0.5, t_pre=0.0995).t[0] == pytest.approx(-0.1)
    for bad in (-0.1, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="t_pre must be a finite number >= 0"):
            sim.run(0.5, t_pre=bad)
    with pytest.raises(ValueError, match="t_pre"):
        sim.run(0.5, t_pre="x")
