"""``controller.feedforward.method = "held"`` in experiment files: the held-input feedforward."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.config.schema import ConfigError
from servofunnel.core.feedforward import HeldInputFeedforward
from servofunnel.experiments.build import (
    check_experiment,
    load_experiment,
    simulate_experiment,
)


def _feedforward(controller):
    found = [v for v in vars(controller).values() if isinstance(v, HeldInputFeedforward)]
    assert len(found) == 1
    return found[0]


@pytest.mark.parametrize(
    ("name", "method", "degree"),
    [("ffw_P5_1kHz", "exact", (1,)), ("three_mass_rd3_1kHz", "midpoint", (3,))],
)
def test_held_selects_the_held_input_feedforward_for_any_relative_degree(name, method, degree):
    exp = load_experiment(name, ["controller.feedforward.method=held", "duration=1.0"])
    _, ctrl = check_experiment(exp)
    ffw = _feedforward(ctrl)
    assert ffw.method == method and ffw.relative_degree == degree
    assert ffw.dt == 1.0 / exp.rate
    res = simulate_experiment(exp)
    assert res.status == "ok" and np.all(np.isfinite(res["u"]))


def test_held_feedforward_alone_tracks_the_three_mass_load_on_a_bench_without_delay():
    """Feedforward only, on the shipped chain's bench (RK4 plant, encoder, Coulomb friction
    compensated), with the actuator's one-sample delay and 0.16 ms lag removed: held 3.9e-7,
    Euler 2.3e-3 rad/s. With them (the shipped bench), the actuator dominates unless the
    feedforward compensates it: held 9.1e-3, Euler 6.8e-3; compensate = "bench": 4.4e-7
    (test_held_compensation.py)."""
    errs = {}
    for method in ("euler", "held"):
        exp = load_experiment(
            "three_mass_rd3_1kHz",
            [
                f"controller.feedforward.method={method}",
                "controller.feedback.scale=1e-12",
                "bench.delay=0",
                "bench.lag=0.0",
                "duration=3.0",
            ],
        )
        res = simulate_experiment(exp)
        assert res.status == "ok"
        errs[method] = float(np.max(np.abs(res.e_true)))
    print(f"three-mass bench without delay and lag, max |e|: {errs}")
    assert errs["held"] < 1e-5 and errs["euler"] > 1e-3


def test_held_is_refused_where_it_does_not_apply():
    with pytest.raises(ConfigError, match=r"controller\.feedforward\.table_rate.*must equal rate"):
        check_experiment(
            load_experiment(
                "ffw_P5_1kHz",
                [
                    "controller.feedforward.method=held",
                    "controller.feedforward.mode=table",
                    "controller.feedforward.table_rate=2000.0",
                ],
            )
        )
    with pytest.raises(ConfigError, match=r"controller\.feedforward\.method.*stable_inversion"):
        check_experiment(
            load_experiment("nmp_combined_lam2_1kHz", ["controller.feedforward.method=held"])
        )
    with pytest.raises(ConfigError, match=r"controller\.feedforward\.method.*one of"):
        load_experiment("ffw_P5_1kHz", ["controller.feedforward.method=gauss"])


def test_held_table_equals_the_online_held_feedforward():
    runs = {}
    for mode in ("online", "table"):
        exp = load_experiment(
            "ffw_P5_1kHz",
            ["controller.feedforward.method=held", f"controller.feedforward.mode={mode}",
             "duration=1.0"],
        )  # fmt: skip
        runs[mode] = simulate_experiment(exp)
    np.testing.assert_array_equal(runs["online"]["u"], runs["table"]["u"])
