"""How the composed sample map is generated and fed does not change a bit of a run.

The blocks' bodies are inlined into the composed map (no call glue), and a run stores its
exogenous data signal-major (each block's columns contiguous for numpy; the C loop
gathers ``w_k``). Both are speed-ups only: the same operations in the same order.
"""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel import ExponentialFunnel, FunnelController, paper_reference
from servofunnel.core import kernels
from servofunnel.sim import simulator as simulator_module
from servofunnel.sim.bench import torsional_bench
from servofunnel.sim.simulator import Simulator

RATE = 1000.0
needs_c = pytest.mark.skipif(kernels.backend() != "c", reason="needs the C backend")


def _controller():
    return FunnelController(
        paper_reference(), ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate"
    )


def _bench():
    # Coulomb friction high enough to stick and break away (the split substep runs)
    return torsional_bench(Fc=1.5)


@needs_c
def test_inlined_blocks_give_the_bits_of_plain_calls(monkeypatch):
    runs = []
    for inline in (True, False):
        monkeypatch.setattr(simulator_module, "_INLINE_BLOCKS", inline)
        sim = Simulator(_bench(), _controller(), RATE)
        runs.append((sim._lib.path, sim.run(4.0, seed=3)))
    (path_a, a), (path_b, b) = runs
    assert path_a != path_b  # really two different generated codes
    assert a.status == b.status and len(a.t) == len(b.t) > 1000
    assert a.signals.keys() == b.signals.keys()
    for name in a.signals:
        np.testing.assert_array_equal(a.signals[name], b.signals[name], err_msg=name)


@needs_c
def test_signal_major_and_sample_major_exogenous_data_give_the_same_log():
    """The C loop reads ``w_k`` in place (sample-major) or gathers it (signal-major)."""
    sim = Simulator(_bench(), _controller(), RATE)
    N = 2001
    t = np.arange(N) * sim.dt  # the grid run() builds
    W_rows = sim.exogenous(t, np.random.default_rng(5))  # (N, n_w), C order: rows w_k
    assert W_rows.flags.c_contiguous and W_rows.shape[1] >= 2
    W_cols = np.empty((W_rows.shape[1], N)).T  # signal-major, as run() stores it
    W_cols[...] = W_rows
    P = sim.parameters(1.0)
    logs = []
    for W in (W_rows, W_cols):
        log, _code, k = sim._run_compiled(t, sim.initial_state(), W, P)
        logs.append(log[:, :k])
    assert logs[0].shape == logs[1].shape and logs[0].shape[1] > 100
    np.testing.assert_array_equal(logs[0], logs[1])
    # and the run itself (signal-major) equals the sample-major loop
    res = sim.run((N - 1) / RATE, seed=5)
    k = logs[0].shape[1]
    np.testing.assert_array_equal(res.u[:k], logs[0][list(sim.layout.names).index("u")])
