"""Experiment files: feedforward mode ``stable_inversion`` and ``output_lambda`` (issue 15)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from servofunnel.config.schema import ConfigError
from servofunnel.experiments.build import build_reference, load_experiment, simulate_experiment
from servofunnel.experiments.catalog import experiment_text

NAME = "nmp_combined_lam2_1kHz"


def _y_lam_error(res, cfg) -> float:
    lam = cfg["controller"]["feedforward"]["output_lambda"]
    v = res.signals["v"]
    y = v[:, 0] + lam * (v[:, 1] - v[:, 0])
    return float(np.max(np.abs(y - build_reference(cfg)(res.t)[:, 0])))


def test_shipped_file_tracks_the_non_minimum_phase_output_pre_actuated():
    exp = load_experiment(NAME)
    res = simulate_experiment(exp)
    assert res.status == "ok"
    assert res.t[0] == pytest.approx(-0.477)  # ceil(T_pre / dt) dt, T_pre = 8 / 16.8 s
    assert res.meta["t_pre"] == pytest.approx(0.477)
    assert res.meta["transient"] == [0.0, 5.0] and res.meta["stationary"] == [5.0, 6.0]
    assert np.abs(res.signals["u_ffw"][0]) > 0  # the table acts from the first sample on
    # the logged reference is the inverse model's phi1' (the measured, collocated output)
    assert np.max(np.abs(res.signals["e"])) < 0.5
    err = _y_lam_error(res, exp.config)
    print(f"{NAME}: max |y_lam - y_ref| = {err:.3g} rad/s")  # 0.059
    assert err < 0.1


def test_t_pre_from_the_file():
    res = simulate_experiment(load_experiment(NAME, ["controller.feedforward.T_pre=0.2"]))
    assert res.t[0] == pytest.approx(-0.2)


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        (["controller.feedforward.mode=online"], "output_lambda: 2 > 1 gives a non-minimum"),
        (["controller.feedforward.mode=table"], "output_lambda: 2 > 1 gives a non-minimum"),
        (
            ["controller.feedforward.mode=online", "controller.feedforward.output_lambda=0.5",
             "controller.feedforward.T_pre=0.3"],
            "T_pre: applies to mode = 'stable_inversion' only",
        ),
        (["controller.feedforward.output_lambda=1.0"], "output_lambda: must be != 1"),
        (["controller.feedforward.T_post=-1"], "T_post: must be >= 0"),
        (["controller.feedforward.table_rate=2000"], "table_rate: does not apply"),
    ],
)  # fmt: skip
def test_bad_fields_are_one_line(overrides, needle):
    with pytest.raises(ConfigError, match=needle) as info:
        load_experiment(NAME, overrides)
    assert "\n" not in str(info.value)


def test_stable_inversion_needs_a_rest_to_rest_reference():
    doc = tomllib.loads(experiment_text(NAME))
    doc["reference"] = {"type": "constant", "value": 1.0}
    with pytest.raises(ConfigError, match="needs a rest-to-rest 'polynomial' reference"):
        load_experiment(doc)


ARM = "nmp_arm_combined_1kHz"


def _arm(params=None, *, feedback=True):
    from servofunnel.core.systems import ARM_NOMINAL, arm_tip_angle

    doc = tomllib.loads(experiment_text(ARM))
    for name, value in (params or {}).items():  # the bench differs, the nominal does not
        doc["model"]["params"][name] = value
        doc["controller"]["feedforward"]["model"][name] = ARM_NOMINAL[name]
    if not feedback:
        del doc["controller"]["feedback"]
    exp = load_experiment(doc)
    res = simulate_experiment(exp)
    q = res.signals["q"]
    tip = arm_tip_angle(q[:, 0], q[:, 1], 0.5, 0.5)
    return res, float(np.max(np.abs(tip - build_reference(exp.config)(res.t)[:, 0])))


def test_arm_file_tracks_the_tip_with_the_funnel_on_the_joint_velocity():
    res, err = _arm()
    assert res.status == "ok" and res.t[0] == pytest.approx(-0.362)  # T_pre = 8 / 22.1 s
    assert np.abs(res.signals["u_ffw"]).max() > 1.0
    # the logged reference is the inverse model's q1' (the bench measures q1')
    assert np.max(np.abs(res.signals["e"])) < 0.1
    print(f"{ARM}: max |tip - y_ref| = {err:.3g} rad")  # 8.5e-4
    assert err < 2e-3


@pytest.mark.parametrize("params", [{"m2": 0.6}, {"J1": 0.07}])
def test_arm_funnel_halves_the_tip_error_of_a_wrong_nominal_model(params):
    _, e_comb = _arm(params)
    _, e_ffw = _arm(params, feedback=False)
    print(f"bench {params}: tip error combined {e_comb:.3g}, feedforward only {e_ffw:.3g}")
    # m2 +20 %: 0.059 vs 0.121 rad; J1 +40 %: 0.021 vs 0.045 rad
    assert e_comb < 0.6 * e_ffw


def test_a_feedback_on_the_non_minimum_phase_output_itself_is_refused():
    doc = tomllib.loads(experiment_text(ARM))
    doc["model"]["params"]["output"] = "tip_angle"  # the bench would measure the tip
    with pytest.raises(ConfigError, match="feedback needs a minimum-phase measurement"):
        simulate_experiment(load_experiment(doc))
