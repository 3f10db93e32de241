"""Simulator checks at build time and what a run records about its feedforward."""

from __future__ import annotations

import json

import numpy as np
import pytest

from servofunnel.core.feedback import ExponentialFunnel, HigherOrderFunnelController
from servofunnel.core.feedforward import ServoConstraintFeedforward
from servofunnel.core.reference import PolynomialTransition
from servofunnel.core.systems import torsional_oscillator
from servofunnel.core.twodof import TwoDOFController
from servofunnel.sim.bench.presets import torsional_bench
from servofunnel.sim.results import read_run_json
from servofunnel.sim.simulator import Simulator, feedforward_estimate

IDEAL = dict(
    sensor="ideal", noise_std=0.0, Fc=0.0, Fs=0.0, lag=None, delay=0, gain=1.0, saturation=None
)
REF = PolynomialTransition(0.0, 2.0, 0.0, 0.4)


@pytest.mark.parametrize("backend", ["compiled", "python"])
def test_measured_derivatives_from_a_one_entry_sensor_are_refused(backend):
    """A relative-degree-2 law on measured [y, y'] cannot take the sensor's lone y."""
    fb = HigherOrderFunnelController(
        REF, ExponentialFunnel(1.0, 1.0, 0.2), relative_degree=2, derivatives="measured"
    )
    assert fb.n_in == 2
    with pytest.raises(ValueError, match=r"measurement of 2 entries.*delivers 1"):
        Simulator(torsional_bench(**IDEAL), fb, 1000.0, backend=backend)


def test_estimated_derivatives_take_the_sensor_output():
    fb = HigherOrderFunnelController(REF, ExponentialFunnel(1.0, 1.0, 0.2), relative_degree=2)
    sim = Simulator(torsional_bench(**IDEAL), fb, 1000.0)
    assert sim.blocks["controller"].n_in == sim.blocks["sensor"].n_out == 1


def test_run_json_carries_the_feedforward_error_estimate(tmp_path):
    """The estimate in the run's meta is the solver's own, and survives save/load."""
    rate = 1000.0
    ffw = ServoConstraintFeedforward(torsional_oscillator(), REF, 1.0 / rate, error_tol=1e-9)
    ctrl = TwoDOFController(ffw, None, reference=REF)
    res = Simulator(torsional_bench(**IDEAL), ctrl, rate).run(0.6)
    assert res.status == "ok"
    traj = ffw.last_trajectory
    assert traj is not None and traj.error_estimate is not None
    est = res.meta["feedforward_estimate"]
    assert est["error_estimate_max"] == pytest.approx(traj.error_estimate_max, rel=0, abs=0)
    assert est["error_estimate_max"] > 0 and np.isfinite(est["error_estimate_max"])
    # an independent view of the same number: the coarse solve's difference, / (2^1 - 1)
    coarse = ServoConstraintFeedforward(torsional_oscillator(), REF, 2.0 / rate)
    uc = coarse.solve(0.6, estimate_error=False).u
    diff = np.max(np.abs(traj.u[1 : 2 * len(uc) : 2][: len(uc) - 1] - uc[: len(uc) - 1]))
    assert est["error_estimate_max"] == pytest.approx(diff, rel=1e-6)
    assert est["estimate_exceeds"] is True and est["error_tol"] == 1e-9
    assert est["method"] == "euler" and est["dt"] == 1.0 / rate
    res.save(tmp_path / "run")
    saved = read_run_json(tmp_path / "run")
    assert saved["meta"]["feedforward_estimate"] == json.loads(json.dumps(est))


def test_no_feedforward_no_estimate():
    fb = HigherOrderFunnelController(REF, ExponentialFunnel(1.0, 1.0, 0.2), relative_degree=1)
    assert feedforward_estimate(fb) is None
    assert feedforward_estimate(None) is None
