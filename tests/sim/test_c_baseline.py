"""The hand-written C loop of the torsional bench (benchmarks/c_baseline) equals the simulator.

The C loop is the limit the compiled sample map is timed against (benchmarks/bench_sim.py);
this test makes sure it simulates the same thing: u and y equal to 1e-9 on every sample
and the run ends at the same sample, for the documented bench and for other values
(friction stops and breakaways in both directions, saturation active).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from servofunnel import (
    ExponentialFunnel,
    FunnelController,
    ServoConstraintFeedforward,
    TwoDOFController,
    paper_reference,
    torsional_oscillator,
)
from servofunnel.sim.bench import torsional_bench
from servofunnel.sim.simulator import Simulator

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from c_baseline.driver import compile_loop, exogenous, parameters, run_c

pytestmark = pytest.mark.skipif(
    shutil.which("cc") is None and shutil.which("gcc") is None, reason="needs a C compiler"
)


@pytest.fixture(scope="module")
def loop():
    return compile_loop()


def _controller(rate, funnel=(5.0, 0.3, 0.3), f_act=0.08, f_fric=0.16):
    ref = paper_reference()
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, 1.0 / rate)
    fb = FunnelController(ref, ExponentialFunnel(*funnel), on_boundary="saturate")
    return TwoDOFController(ffw, fb, f_act=f_act, f_fric=f_fric)


@pytest.mark.parametrize(
    ("overrides", "rate", "duration", "seed"),
    [
        ({}, 2000.0, 15.0, 3),  # the README's combined controller: leaves the funnel at 14.3 s
        ({}, 1000.0, 10.0, 0),
        ({"Fc": 0.5, "I1": 0.2, "noise_std": 0.05, "saturation": 2.0}, 1000.0, 8.0, 7),
    ],
)
def test_c_loop_equals_the_simulator(loop, overrides, rate, duration, seed):
    bench = torsional_bench(**overrides)
    ctrl = _controller(rate)
    res = Simulator(bench, ctrl, rate).run(duration, seed=seed)
    u, y = run_c(loop, parameters(bench, ctrl, rate), exogenous(ctrl, rate, duration, seed))
    assert len(u) == len(res.u)
    np.testing.assert_allclose(u, res.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(y, res.y, rtol=0, atol=1e-9)
    # the run exercises what the loop is about: stick-slip and a moving encoder
    v1 = res["v"][:, 0]
    assert np.any(v1 == 0.0) and np.any(v1 > 0.0)
    assert np.ptp(y) > 0.1


def test_uncovered_bench_is_refused():
    ctrl = _controller(1000.0)
    with pytest.raises(ValueError, match="Fs == Fc"):
        parameters(torsional_bench(Fs=3.0), ctrl, 1000.0)
    with pytest.raises(ValueError, match="sensor"):
        parameters(torsional_bench(sensor="ideal"), ctrl, 1000.0)
