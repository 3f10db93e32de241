"""The plant's symbolic sample map is cached by structure, never by parameter values or dt."""

from __future__ import annotations

import numpy as np

from servofunnel.core import blocks as blocks_module
from servofunnel.sim.bench import torsional_bench

DT = 5e-4


def _run(bench, steps: int = 400, dt: float = DT) -> np.ndarray:
    """Open-loop stick-slip run of the plant block alone (torque steps in both directions)."""
    blk = bench.plant.sample_block(dt)
    x = np.asarray(blk.x0, dtype=float).copy()
    ns = bench.plant.substeps
    out = []
    for k in range(steps):
        tau = 3.0 * np.sign(np.sin(2 * np.pi * k / 150.0)) * np.ones(ns)
        xn, _, log = blk.fn(k * dt, x, tau, np.zeros(0), blk.p)
        x = np.asarray(xn, dtype=float).reshape(-1)
        out.append(np.concatenate([x, np.asarray(log, dtype=float).reshape(-1)]))
    return np.array(out)


def test_same_structure_shares_the_map_and_values_stay_runtime():
    blocks_module._FUNCTIONS.clear()
    a = torsional_bench()
    b = torsional_bench(I1=0.2, k=1.5, Fc=1.5)  # other values, same structure (Fs = Fc)
    fa = a.plant.sample_block(DT).fn
    fb = b.plant.sample_block(DT).fn
    assert fa is fb
    assert _plants() == 1
    cached = _run(b)
    blocks_module._FUNCTIONS.clear()
    fresh = _run(b)  # built from b alone
    np.testing.assert_array_equal(cached, fresh)
    assert not np.array_equal(_run(a), fresh)  # the values do matter
    assert np.any(fresh[:, 2 * a.model.n] == 1.0) and np.any(fresh[:, 2 * a.model.n] == 0.0)


def test_structure_changes_build_another_map():
    blocks_module._FUNCTIONS.clear()
    base = torsional_bench().plant.sample_block(DT).fn
    others = [
        torsional_bench(Fs=2.5).plant.sample_block(DT).fn,  # Stribeck term on
        torsional_bench(substeps=2).plant.sample_block(DT).fn,
        torsional_bench(method="heun").plant.sample_block(DT).fn,
    ]
    assert all(f is not base for f in others)
    assert len({id(f) for f in others}) == len(others)
    assert _plants() == 1 + len(others)


def _plants() -> int:
    return sum(1 for k in blocks_module._FUNCTIONS if k[0] == "plant")


def test_the_period_is_a_number_not_structure():
    """Another dt shares the map; its run equals the run of a map built for that dt alone."""
    blocks_module._FUNCTIONS.clear()
    bench = torsional_bench()
    f1 = bench.plant.sample_block(DT).fn
    f2 = bench.plant.sample_block(DT / 3).fn
    assert f1 is f2 and _plants() == 1
    assert bench.plant.sample_block(DT / 3).p[-1] == DT / 3
    shared = _run(bench, dt=DT / 3)
    blocks_module._FUNCTIONS.clear()
    fresh = _run(bench, dt=DT / 3)
    np.testing.assert_array_equal(shared, fresh)
    assert not np.allclose(shared, _run(bench))  # the period does matter
