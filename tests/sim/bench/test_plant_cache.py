"""The plant's symbolic sample map is cached by structure, never by parameter values."""

from __future__ import annotations

import numpy as np

from servofunnel.sim.bench import plant as plant_module
from servofunnel.sim.bench import torsional_bench

DT = 5e-4


def _run(bench, steps: int = 400) -> np.ndarray:
    """Open-loop stick-slip run of the plant block alone (torque steps in both directions)."""
    blk = bench.plant.sample_block(DT)
    x = np.asarray(blk.x0, dtype=float).copy()
    ns = bench.plant.substeps
    out = []
    for k in range(steps):
        tau = 3.0 * np.sign(np.sin(2 * np.pi * k / 150.0)) * np.ones(ns)
        xn, _, log = blk.fn(k * DT, x, tau, np.zeros(0), blk.p)
        x = np.asarray(xn, dtype=float).reshape(-1)
        out.append(np.concatenate([x, np.asarray(log, dtype=float).reshape(-1)]))
    return np.array(out)


def test_same_structure_shares_the_map_and_values_stay_runtime():
    plant_module._BLOCK_CACHE.clear()
    a = torsional_bench()
    b = torsional_bench(I1=0.2, k=1.5, Fc=1.5)  # other values, same structure (Fs = Fc)
    fa = a.plant.sample_block(DT).fn
    fb = b.plant.sample_block(DT).fn
    assert fa is fb
    assert len(plant_module._BLOCK_CACHE) == 1
    cached = _run(b)
    plant_module._BLOCK_CACHE.clear()
    fresh = _run(b)  # built from b alone
    np.testing.assert_array_equal(cached, fresh)
    assert not np.array_equal(_run(a), fresh)  # the values do matter
    assert np.any(fresh[:, 2 * a.model.n] == 1.0) and np.any(fresh[:, 2 * a.model.n] == 0.0)


def test_structure_changes_build_another_map():
    plant_module._BLOCK_CACHE.clear()
    base = torsional_bench().plant.sample_block(DT).fn
    others = [
        torsional_bench(Fs=2.5).plant.sample_block(DT).fn,  # Stribeck term on
        torsional_bench(substeps=2).plant.sample_block(DT).fn,
        torsional_bench(method="heun").plant.sample_block(DT).fn,
        torsional_bench().plant.sample_block(DT / 2).fn,
    ]
    assert all(f is not base for f in others)
    assert len({id(f) for f in others}) == len(others)
    assert len(plant_module._BLOCK_CACHE) == 1 + len(others)
