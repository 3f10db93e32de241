"""Rebinding a simulator when only numbers change builds no symbolic expression.

Counted, not timed: every CasADi symbol created (``SX.sym``, ``MX.sym``) during the rebinds.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from servofunnel.core.blocks import function_cache_info
from servofunnel.core.feedback import FunnelController, paper_funnel
from servofunnel.core.reference import paper_reference
from servofunnel.core.twodof import TwoDOFController
from servofunnel.sim.bench.presets import torsional_bench
from servofunnel.sim.simulator import Simulator


def _controller(name: str = "P_fb6"):
    fb = FunnelController(paper_reference(), paper_funnel(name), on_boundary="saturate")
    return TwoDOFController(None, fb)


@pytest.fixture
def symbols(monkeypatch):
    """The number of CasADi symbols created since the fixture started."""
    count = [0]
    for cls in (ca.SX, ca.MX):
        orig = cls.sym

        def sym(*args, _orig=orig, **kwargs):
            count[0] += 1
            return _orig(*args, **kwargs)

        monkeypatch.setattr(cls, "sym", staticmethod(sym))
    return count


BENCHES = [
    {"I1": 0.12, "Fc": 1.5, "noise_std": 0.01},
    {"k": 1.3, "lag": 2e-4, "counts_per_rev": 4096.0},
    {"d": 0.002, "saturation": 8.0, "cutoff_hz": 150.0, "Fc": 2.4},
]


@pytest.mark.parametrize("check_plant", [False, True])
def test_rebind_to_new_numbers_builds_nothing_and_equals_a_fresh_build(symbols, check_plant):
    ctrl = _controller()
    sim = Simulator(torsional_bench(), ctrl, 1000.0)
    sim.run(0.2)  # everything built
    builds = function_cache_info()["builds"]
    results = []
    benches = [torsional_bench(**v) for v in BENCHES]  # new objects: model, sensor, actuator
    n0 = symbols[0]
    for bench in benches:
        assert sim.rebind(bench, ctrl, check_plant=check_plant) is None
        results.append(sim.run(3.0))
    assert symbols[0] == n0  # not one symbolic expression built
    assert function_cache_info()["builds"] == builds
    for values, res in zip(BENCHES, results, strict=True):
        fresh = Simulator(torsional_bench(**values), _controller(), 1000.0).run(3.0)
        for k, v in fresh.signals.items():
            np.testing.assert_array_equal(res.signals[k], v, err_msg=k)


def test_a_new_controller_object_builds_only_its_own_law(symbols):
    sim = Simulator(torsional_bench(), _controller(), 1000.0)
    bench, ctrl = torsional_bench(I1=0.15), _controller("P_fb2")
    n0 = symbols[0]
    assert sim.rebind(bench, ctrl) is None
    # the controller's block: five symbols (t, x, inp, w, p); the bench's blocks: none
    assert symbols[0] - n0 == 5
