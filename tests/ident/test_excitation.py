"""The shipped excitation experiments validate and run; the open-loop command is exact."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.config.schema import ConfigError
from servofunnel.core.reference import MultisineReference
from servofunnel.experiments.build import (
    build_controller,
    check_experiment,
    load_experiment,
    simulate_experiment,
)
from servofunnel.experiments.excitation import OpenLoopInput
from servofunnel.sim.bench import torsional_bench

NAMES = [
    "excite_torque_multisine_1kHz",
    "excite_torque_chirp_1kHz",
    "excite_multisine_1kHz",
    "excite_chirp_1kHz",
]


@pytest.mark.parametrize("name", NAMES)
def test_excitation_experiments_run(name):
    exp = load_experiment(name, ["duration=4.0"])
    res = simulate_experiment(exp)
    assert res.status == "ok", res.events
    u, y = np.asarray(res["u"]), np.asarray(res["y"])
    assert np.std(u) > 0 and np.std(y) > 0.1
    if exp.config["controller"]["open_loop"] is not None:
        # the command is the signal itself at the sample instants, no feedback
        sig = build_controller(exp.config).signal
        np.testing.assert_allclose(u, sig(res.t)[:, 0], rtol=0, atol=1e-12)


def test_open_loop_excludes_feedback():
    with pytest.raises(
        ConfigError, match=r"controller\.open_loop: excludes feedforward and feedback"
    ):
        load_experiment(
            {
                "rate": 1000.0,
                "controller": {"open_loop": {"type": "sine"}, "feedback": {"type": "funnel"}},
            }
        )
    cfg = {
        "rate": 1000.0,
        "controller": {"open_loop": {"type": "multisine", "f_min": 5.0, "f_max": 1.0}},
    }
    with pytest.raises(ConfigError, match="f_min <= f_max"):
        check_experiment(load_experiment(cfg))


def test_open_loop_block_and_step_agree(run_both):
    sig = MultisineReference.schroeder(0.5, 20.0, 10, 0.2)
    a, b = run_both(torsional_bench(), lambda: OpenLoopInput(sig), 1000.0, 1.0, seed=3)
    # the block's sin is C's, step's numpy's: equal to rounding
    np.testing.assert_allclose(np.asarray(a["u"]), np.asarray(b["u"]), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(a["y"]), np.asarray(b["y"]), rtol=0, atol=1e-9)
