"""The studies engine treats the sampling rate as a number: a rate sweep compiles once."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core import kernels
from servofunnel.experiments.build import load_experiment, simulate_experiment
from servofunnel.studies.execute import clear_cache, simulate_cached
from servofunnel.studies.plan import structure_key

# 20 rates (the bench's 100 Hz filter needs > 200 Hz; whole-Hz rates keep the table
# feedforward's end on its grid)
RATES = [250.0, 300.0, 350.0, 400.0, 450.0, 500.0, 600.0, 625.0, 700.0, 750.0, 800.0, 900.0,
         1000.0, 1200.0, 1250.0, 1500.0, 1600.0, 1750.0, 1800.0, 2000.0]  # fmt: skip


def _sample_map_requests(since: int) -> list[tuple[str, bool]]:
    stats = kernels.compile_stats()
    new = stats["recent"][len(stats["recent"]) - (stats["requests"] - since) :]
    return [(key, fresh) for key, names, fresh in new if "sf_sample" in names]


@pytest.mark.parametrize("base", ["fb_P6_2kHz", "combined_P6_2kHz"])
def test_rate_sweep_through_the_engine_builds_one_sample_map(base):
    exps = [load_experiment(base, ["duration=3.0", f"rate={r!r}"]) for r in RATES]
    assert len({structure_key(e.config) for e in exps}) == 1  # the rate is not structure
    delayed = load_experiment(base, ["bench.delay=2"])
    assert structure_key(delayed.config) != structure_key(exps[0].config)  # samples are
    clear_cache()
    start = kernels.compile_stats()["requests"]
    cached = [simulate_cached(e.config) for e in exps]
    assert len(_sample_map_requests(start)) == 1  # one simulator built, then rebound
    for exp, a in zip(exps, cached, strict=True):
        b = simulate_experiment(exp)  # a simulator built for this rate alone
        assert a.status == b.status and len(a.t) == len(b.t) == round(3.0 * exp.rate) + 1
        assert set(a.signals) == set(b.signals)
        for k in b.signals:
            np.testing.assert_allclose(a.signals[k], b.signals[k], rtol=0, atol=1e-12)
    assert abs(cached[0].signals["y"][-1] - cached[-1].signals["y"][-1]) > 1e-6
