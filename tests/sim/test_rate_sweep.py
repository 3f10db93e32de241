"""The sampling period is a number of the compiled sample map, not part of its code.

A sweep over 20 rates rebinds one simulator and compiles the sample map once (counted by
:func:`servofunnel.core.kernels.compile_stats`, in a private kernel cache, not timed);
every rate's run equals a simulator built for that rate alone.
"""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core import blocks, kernels
from servofunnel.core.feedback import FunnelController, paper_funnel
from servofunnel.core.reference import paper_reference
from servofunnel.core.twodof import TwoDOFController
from servofunnel.sim.bench.integrators import BenchError
from servofunnel.sim.bench.presets import torsional_bench
from servofunnel.sim.simulator import Simulator

RATES = np.linspace(200.0, 2000.0, 20)
DURATION = 4.0  # the paper's reference is at 2.7 rad/s by then: the bench moves

BENCHES = {
    # encoder + first-order filter (below 100 Hz, the Nyquist frequency at 200 Hz),
    # first-order lag, one sample delay, stick-slip friction
    "default": {"cutoff_hz": 80.0},
    # Butterworth filter, second-order current loop, two samples delay, Stribeck friction
    "butter2_current_loop": {
        "filter": "butter2",
        "cutoff_hz": 80.0,
        "current_loop_hz": 400.0,
        "current_loop_zeta": 0.6,
        "delay": 2,
        "Fs": 2.6,
    },
}


def _controller():
    fb = FunnelController(paper_reference(), paper_funnel("P_fb6"), on_boundary="saturate")
    return TwoDOFController(None, fb)


def _sample_keys(since: int) -> list[tuple[str, bool]]:
    recent = kernels.compile_stats()["recent"]
    n_new = kernels.compile_stats()["requests"] - since
    return [(key, fresh) for key, names, fresh in recent[len(recent) - n_new :]
            if "sf_sample" in names]  # fmt: skip


def _signals(res) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in res.signals.items()}


@pytest.mark.parametrize("which", sorted(BENCHES))
def test_a_20_rate_sweep_compiles_the_sample_map_once(which, tmp_path, monkeypatch):
    monkeypatch.setenv("SERVOFUNNEL_CACHE", str(tmp_path))
    monkeypatch.setattr(kernels, "_loaded", {})  # nothing loaded: a request compiles or reads
    bench = torsional_bench(**BENCHES[which])
    start = kernels.compile_stats()["requests"]
    compiled0 = kernels.compile_stats()["compiled"]
    sim = Simulator(bench, _controller(), RATES[0])
    swept = {}
    for rate in RATES:
        # a new controller and bench object each time, as a study builds them
        bench = torsional_bench(**BENCHES[which])
        assert sim.rebind(bench, _controller(), rate=rate) is None
        assert sim.rate == rate and sim.dt == 1.0 / rate
        res = sim.run(DURATION)
        assert res.meta["rate"] == rate and len(res.t) == round(DURATION * rate) + 1
        swept[rate] = _signals(res)
    keys = _sample_keys(start)
    assert len(keys) == 1 and keys[0][1]  # one request, and it ran the compiler
    assert kernels.compile_stats()["compiled"] - compiled0 == 1
    # each rate against a simulator built for it alone, every block function built anew
    # for that rate (no structure cache): the same library (one key) ...
    start = kernels.compile_stats()["requests"]
    for rate in RATES:
        monkeypatch.setattr(blocks, "_FUNCTIONS", {})
        fresh = _signals(Simulator(torsional_bench(**BENCHES[which]), _controller(), rate).run(
            DURATION
        ))
        assert fresh.keys() == swept[rate].keys()
        for name, v in fresh.items():
            np.testing.assert_allclose(swept[rate][name], v, rtol=0, atol=1e-12, err_msg=name)
    keys = _sample_keys(start)
    assert len(keys) == len(RATES) and len({k for k, _ in keys}) == 1
    assert not any(fresh for _, fresh in keys)  # ... and no compilation
    # ... and the rate does matter: the runs differ (the period enters through P)
    y_200, y_2000 = swept[RATES[0]]["y"], swept[RATES[-1]]["y"]
    assert min(np.max(np.abs(y_200)), np.max(np.abs(y_2000))) > 1.0
    assert abs(y_200[-1] - y_2000[-1]) > 1e-6


def test_rebind_to_a_rate_the_bench_refuses_raises_and_changes_nothing():
    sim = Simulator(torsional_bench(), _controller(), 1000.0)
    with pytest.raises(BenchError, match="Nyquist"):
        sim.rebind(torsional_bench(), _controller(), rate=150.0)  # 100 Hz filter, 75 Hz Nyquist
    with pytest.raises(ValueError, match="rate must be > 0 Hz"):
        sim.rebind(torsional_bench(), _controller(), rate=0.0)
    assert sim.rate == 1000.0 and sim.dt == 1e-3


def test_rebind_refuses_another_structure():
    """A delay is a number of samples (the state size): another delay is another map."""
    sim = Simulator(torsional_bench(), _controller(), 1000.0)
    assert sim.rebind(torsional_bench(delay=2), _controller(), rate=500.0) == "actuator"
    assert sim.rate == 1000.0
