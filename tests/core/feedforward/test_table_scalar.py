"""FeedforwardTable's scalar read-out equals its array read-out bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.core.feedforward import FeedforwardTable
from servofunnel.core.feedforward.trajectory import FeedforwardTrajectory

DT = 1e-3
K = 50


def _trajectory(m: int) -> FeedforwardTrajectory:
    rng = np.random.default_rng(m)
    t = np.arange(K) * DT + 0.25
    u = rng.standard_normal((K, m))
    return FeedforwardTrajectory(
        t=t,
        q=np.zeros((K, 1)),
        v=np.zeros((K, 1)),
        u=u,
        iterations=np.ones(K, dtype=int),
        residual=np.zeros(K),
        converged=np.ones(K, dtype=bool),
        method="euler",
        dt=DT,
    )


@pytest.mark.parametrize("interpolation", ["hold", "linear"])
@pytest.mark.parametrize("m", [1, 2])
@settings(max_examples=300, deadline=None)
@given(x=st.floats(-0.01, 1.01))
def test_scalar_equals_array(interpolation, m, x):
    tab = FeedforwardTable(_trajectory(m), interpolation)
    t = tab.t0 + x * (tab.t_end - tab.t0)
    try:
        expected = tab(np.array([t]))[0]
    except ValueError as exc:  # outside the span: the same error
        with pytest.raises(ValueError) as info:
            tab(t)
        assert str(info.value) == str(exc)
        return
    np.testing.assert_array_equal(tab(t), expected)


@pytest.mark.parametrize("interpolation", ["hold", "linear"])
def test_scalar_on_the_grid_and_outside(interpolation):
    tab = FeedforwardTable(_trajectory(1), interpolation)
    for k in range(K + 1):
        t = tab.t0 + k * DT
        np.testing.assert_array_equal(tab(t), tab(np.array([t]))[0])
    for bad in (tab.t0 - DT, tab.t_end + DT, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="table's span"):
            tab(bad)


def test_rows_returned_are_read_only():
    traj = _trajectory(1)
    tab = FeedforwardTable(traj, "hold")
    row = tab(tab.t0)
    with pytest.raises(ValueError):
        row[0] = 1.0
    traj.u[0, 0] = 123.0  # the table keeps its own copy
    assert tab(tab.t0)[0] != 123.0
