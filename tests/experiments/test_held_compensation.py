"""``controller.feedforward.compensate = "bench"`` and ``held_method`` in experiment files."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.config.schema import ConfigError
from servofunnel.core.feedforward import HeldInputFeedforward
from servofunnel.core.systems import three_mass_chain, torsional_oscillator
from servofunnel.experiments.build import (
    build_reference,
    check_experiment,
    load_experiment,
    simulate_experiment,
)

HELD = ["controller.feedforward.method=held", "controller.feedforward.compensate=bench"]
NO_FEEDBACK = ["controller.feedback.scale=1e-12"]  # the three-mass file's feedback, off


def _u_ffw(res) -> np.ndarray:
    return np.asarray(res["u_ffw"], dtype=float).reshape(len(res.t), -1)


@pytest.mark.parametrize(
    ("name", "extra", "method"),
    [
        ("ffw_P5_1kHz", [], "exact"),
        (
            "three_mass_rd3_1kHz",
            [*NO_FEEDBACK, "controller.feedforward.held_method=midpoint4"],
            "midpoint4",
        ),
        ("three_mass_rd3_1kHz", [*NO_FEEDBACK, "controller.feedforward.mode=table"], "midpoint"),
    ],
)
def test_a_file_run_sends_what_the_api_computes(name, extra, method):
    """The run's u_ffw is the API's command, sent d samples ahead through the lag."""
    exp = load_experiment(name, [*HELD, *extra, "duration=0.5"])
    cfg = exp.config
    bench, f = cfg["bench"], cfg["controller"]["feedforward"]
    assert (bench["delay"], bench["lag"]) == (1, pytest.approx(1.0 / (2 * np.pi * 1000.0)))
    if name.startswith("ffw"):
        model = torsional_oscillator()
    else:
        model = three_mass_chain(**{k: v for k, v in cfg["model"]["params"].items()})
    api = HeldInputFeedforward(
        model,
        build_reference(cfg),
        1e-3,
        method=None if f["held_method"] == "auto" else f["held_method"],
        tol=f["tol"],
        delay=1,
        lag=bench["lag"],
    )
    assert api.method == method
    res = simulate_experiment(exp)
    assert res.status == "ok"
    want = api.solve(res.t[-1]).u
    np.testing.assert_allclose(_u_ffw(res), want, rtol=1e-12, atol=1e-12)


def test_on_the_shipped_benches_the_compensated_held_feedforward_beats_euler():
    """Feedforward alone, true velocity error over the transition (the bench's friction is
    compensated by f_fric; the encoder is not in e_true). Measured, full runs: ffw_P5 Euler
    4.6e-3, held 4.6e-3, held + compensate 8.8e-9 rad/s; three-mass load Euler 6.8e-3, held
    9.1e-3, held + compensate 4.4e-7, held_method = midpoint4 4.8e-8 rad/s."""
    errs = {}
    for name, extra, dur in (
        ("ffw_P5_1kHz", [], "3.0"),
        ("three_mass_rd3_1kHz", NO_FEEDBACK, "3.0"),
    ):
        for label, sets in (
            ("euler", []),
            ("held", HELD[:1]),
            ("compensated", HELD),
        ):
            res = simulate_experiment(load_experiment(name, [*extra, *sets, f"duration={dur}"]))
            assert res.status == "ok"
            errs[name, label] = float(np.max(np.abs(res.e_true)))
    print({k: f"{v:.2g}" for k, v in errs.items()})
    for name in ("ffw_P5_1kHz", "three_mass_rd3_1kHz"):
        assert errs[name, "compensated"] < 1e-3 * errs[name, "euler"]
        assert errs[name, "held"] > 0.5 * errs[name, "euler"]  # uncompensated: no better
    assert errs["ffw_P5_1kHz", "compensated"] < 1e-7
    assert errs["three_mass_rd3_1kHz", "compensated"] < 1e-6


@pytest.mark.parametrize(
    ("sets", "match"),
    [
        (
            ["controller.feedforward.compensate=bench"],
            r"controller\.feedforward\.compensate.*method = 'held' only, got method = 'euler'",
        ),
        (
            ["controller.feedforward.held_method=midpoint"],
            r"controller\.feedforward\.held_method.*method = 'held' only",
        ),
        (
            [*HELD, "bench.current_loop_hz=1000.0"],
            r"controller\.feedforward\.compensate.*current_loop_hz = 1000.*not modelled",
        ),
        (
            ["controller.feedforward.method=held", "controller.feedforward.held_method=midpoint4"],
            r"controller\.feedforward\.held_method.*'midpoint4' needs relative degree >= 2",
        ),
    ],
)
def test_settings_that_do_not_apply_are_refused_with_the_field(sets, match):
    with pytest.raises(ConfigError, match=match):
        check_experiment(load_experiment("ffw_P5_1kHz", sets))


def test_the_keys_are_in_the_generated_reference_and_refuse_unknown_values():
    from servofunnel.config.schema import describe
    from servofunnel.experiments.schema import EXPERIMENT

    rows = {line.split("`")[1]: line for line in describe(EXPERIMENT).splitlines() if "`" in line}
    assert "'midpoint4'" in rows["controller.feedforward.held_method"]
    assert "bench.lag" in rows["controller.feedforward.compensate"]
    with pytest.raises(ConfigError, match=r"controller\.feedforward\.compensate.*one of"):
        load_experiment("ffw_P5_1kHz", ["controller.feedforward.compensate=always"])
    with pytest.raises(ConfigError, match=r"controller\.feedforward\.held_method.*one of"):
        load_experiment("ffw_P5_1kHz", ["controller.feedforward.held_method=held4"])
