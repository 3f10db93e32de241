"""The three-inertia chain (relative degree 3) as a shipped system and experiment."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core.feedback.tuning import propose_funnel
from servofunnel.core.systems import mass_spring_chain
from servofunnel.core.systems.three_mass import three_mass_chain
from servofunnel.experiments.build import build_reference, load_experiment, simulate_experiment

NAME = "three_mass_rd3_1kHz"


def test_three_mass_chain_is_the_free_mass_spring_chain_and_has_relative_degree_3():
    """Same equations as the independently written free chain; r = 3 with dampers, 5 without."""
    a = three_mass_chain()
    b = mass_spring_chain(
        3, [0.1, 0.05, 0.08], [20.0, 15.0], [0.02, 0.02], output="last_velocity", anchored=False
    )
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, v, u = rng.normal(size=3), rng.normal(size=3), rng.normal(size=1)
        np.testing.assert_allclose(
            np.asarray(a.functions["acc"](q, v, u, a.p_default)),
            np.asarray(b.functions["acc"](q, v, u, b.p_default)),
            rtol=1e-12,
        )
    assert a.relative_degree() == (3,)
    assert three_mass_chain(damping=[0.0, 0.0]).relative_degree() == (5,)
    assert three_mass_chain(output="velocity1").relative_degree() == (1,)
    assert a.output_names == ("phi3_dot",) and a.coordinate_names == ("phi1", "phi2", "phi3")


def test_shipped_setting_is_the_tuning_helpers_proposal_in_input_units():
    exp = load_experiment(NAME)
    cfg = exp.config
    p = propose_funnel(
        three_mass_chain(**cfg["model"]["params"]),
        build_reference(cfg),
        cfg["rate"],
        cfg["duration"],
        input_bound=10.0,
        noise_std=0.1,
    )
    assert p.holds
    fb, gain = cfg["controller"]["feedback"], cfg["bench"]["gain"]
    assert fb["funnel"]["s"] == pytest.approx(p.funnel.s, rel=2e-3)
    assert fb["funnel"]["c"] == pytest.approx(p.funnel.c, rel=2e-3)
    assert fb["scale"] == pytest.approx(p.scale / gain, rel=3e-3)
    assert fb["bandwidth"] == p.bandwidth


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_three_mass_holds_on_its_encoder_bench(seed):
    res = simulate_experiment(load_experiment(NAME, [f"seed={seed}"]))
    assert res.status == "ok"
    assert np.max(np.abs(res.e_true)) < 0.02  # rad/s, of a 10 rad/s move (measured 0.006-0.010)
    assert np.max(np.asarray(res.signals["w_norm"])) < 0.5


def test_a_sixteen_times_stronger_feedback_leaves_the_funnel():
    """The setting matters: the feedback the dampers' zeros allow is small."""
    res = simulate_experiment(load_experiment(NAME, ["controller.feedback.scale=0.0286"]))
    assert res.status == "left_funnel"
    assert res.events[-1].t < 3.0
