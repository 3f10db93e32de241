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
