"""A run's Result holds read-only views of the simulator's log, not copies."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core.feedback import FunnelController, paper_funnel
from servofunnel.core.reference import paper_reference
from servofunnel.core.twodof import TwoDOFController
from servofunnel.sim.bench.presets import torsional_bench
from servofunnel.sim.results import Result
from servofunnel.sim.simulator import Simulator


def test_run_signals_are_read_only_views_of_one_log():
    fb = FunnelController(paper_reference(), paper_funnel("P_fb6"), on_boundary="saturate")
    res = Simulator(torsional_bench(), TwoDOFController(None, fb), 1000.0).run(3.0)
    y, u, q = res["y"], res["u"], res["q"]
    assert _root(y) is _root(u) is _root(q) and _root(y).shape[1] >= len(res)  # one log
    assert q.shape == (len(res), 2) and not q.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        y[0] = 1.0
    # the views hold the values the signals mean: q' = v (trapezoid over 1 ms, to 1e-5 rad
    # where the steps reach 4e-4 rad: a column mixed up would be far off), e = y - y_ref
    np.testing.assert_array_equal(res["v"][:, 0], res["y_true"])  # y = phi1' = v[0]
    v_mid = 0.5 * (res["y_true"][1:] + res["y_true"][:-1])
    np.testing.assert_allclose(np.diff(q[:, 0]), 1e-3 * v_mid, rtol=0, atol=1e-5)
    assert np.max(np.abs(np.diff(q, axis=0))) > 4e-4
    np.testing.assert_array_equal(res["e"], y - res["y_ref"])
    # a second run does not touch the first one's signals
    before = y.copy()
    Simulator(torsional_bench(), TwoDOFController(None, fb), 1000.0).run(3.0, seed=3)
    np.testing.assert_array_equal(y, before)


def _root(a: np.ndarray) -> np.ndarray:
    while a.base is not None:
        a = a.base
    return a


def test_result_copies_unless_told_not_to():
    t = np.linspace(0.0, 1.0, 5)
    u = np.arange(5.0)
    copied, viewed = Result(t, {"u": u}), Result(t, {"u": u}, copy=False)
    u[0] = 9.0
    assert copied["u"][0] == 0.0 and viewed["u"][0] == 9.0
    assert not copied["u"].flags.writeable and not viewed["u"].flags.writeable
    assert u.flags.writeable  # the caller's array itself is left as it was
