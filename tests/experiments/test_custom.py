"""Custom systems in experiment files: a [model] section and a bench composed in the file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from servofunnel.cli.main import main
from servofunnel.config.schema import ConfigError
from servofunnel.experiments.build import load_experiment, simulate_experiment

CHAIN = {
    "name": "chain2",
    "rate": 1000.0,
    "duration": 3.0,
    "model": {
        "system": "mass_spring_chain",
        "params": {
            "n_masses": 2,
            "masses": [0.1, 0.05],
            "stiffness": [20.0, 15.0],
            "damping": [0.02, 0.02],
            "output": "first_velocity",
        },
    },
    "reference": {"type": "polynomial", "yf": 2.0, "tf": 2.0},
    "bench": {
        "gain": 10.0,
        "saturation": 100.0,
        "sensor": "ideal",
        "noise_std": 0.0,
        "delay": 0,
        "lag": 0.0,
        "friction": [{"coordinate": "x1", "Fc": 0.1}],
    },
    "controller": {
        "feedforward": {"f_act": 0.1, "f_fric": 0.01},
        "feedback": {
            "type": "funnel",
            "funnel": {"type": "exponential", "s": 2.0, "q": 1.0, "c": 0.2},
        },
    },
}


def _doc(**changes):
    import copy

    d = copy.deepcopy(CHAIN)
    for path, value in changes.items():
        node = d
        *head, last = path.split("__")
        for k in head:
            node = node.setdefault(k, {})
        if value is None:
            node.pop(last, None)
        else:
            node[last] = value
    return d


def test_a_file_composed_bench_equals_the_same_bench_built_in_code():
    """Every key reaches its part: the run equals one built by hand with the Python API."""
    from servofunnel import (
        ExponentialFunnel,
        FunnelController,
        PolynomialTransition,
        ServoConstraintFeedforward,
        TwoDOFController,
        mass_spring_chain,
    )
    from servofunnel.sim.bench import Actuator, Bench, IdealSensor, Plant
    from servofunnel.sim.bench.friction import CoulombFriction
    from servofunnel.sim.simulator import simulate

    res = simulate_experiment(load_experiment(CHAIN))
    assert res.status == "ok"
    model = mass_spring_chain(**CHAIN["model"]["params"])
    bench = Bench(
        model=model,
        plant=Plant(model, friction=[CoulombFriction("x1", 0.1)]),
        actuator=Actuator(gain=10.0, saturation=100.0, lag=None, delay=0),
        sensor=IdealSensor(noise_std=0.0),
    )
    ref = PolynomialTransition(0.0, 2.0, 0.0, 2.0)
    ctrl = TwoDOFController(
        ServoConstraintFeedforward(model, ref, 1e-3),
        FunnelController(ref, ExponentialFunnel(2.0, 1.0, 0.2), on_boundary="saturate"),
        f_act=0.1,
        f_fric=0.01,
    )
    ref_run = simulate(bench, ctrl, 1000.0, 3.0)
    for name in ("y", "u", "tau", "q", "v", "plant.friction"):
        np.testing.assert_array_equal(res[name], ref_run[name], err_msg=name)
    assert np.max(np.abs(res.e)) < 0.05  # feedforward + funnel track the chain


def test_factory_path_and_shipped_name_build_the_same_model():
    a = load_experiment(CHAIN).config
    b = load_experiment(
        _doc(model__system=None, model__factory="servofunnel.core.systems:mass_spring_chain")
    ).config
    assert a["model"]["params"] == b["model"]["params"]
    ra = simulate_experiment(load_experiment(_doc(duration=0.5)))
    rb = simulate_experiment(
        load_experiment(
            _doc(
                duration=0.5,
                model__system=None,
                model__factory="servofunnel.core.systems:mass_spring_chain",
            )
        )
    )
    np.testing.assert_array_equal(ra.y, rb.y)


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"bench__I1": 0.2}, "bench.I1: belongs to the torsional preset"),
        ({"bench__Fc": 0.2}, "bench.Fc: belongs to the torsional preset"),
        ({"model__params__nosuch": 1}, "model.params.nosuch: not a parameter of the model factory"),
        ({"model__system": "pendulum"}, "model.system: must be one of"),
        (
            {"model__system": None, "model__factory": "nosuch_pkg.m:f"},
            "model.factory: cannot import",
        ),
        ({"model__system": None, "model__factory": "math:nosuch"}, "model.factory: module 'math'"),
        ({"model__system": None, "model__factory": "bad"}, "model.factory: must be 'package"),
        ({"model__system": None}, "model: needs exactly one of"),
        ({"model__extra": 1}, "model.extra: unknown key"),
        ({"model__params__masses": [0.1, -1.0]}, "model.params: mass_spring_chain"),
        (
            {"bench__friction": [{"coordinate": "q9", "Fc": 0.1}]},
            "bench.friction[0].coordinate: must name a coordinate",
        ),
        ({"bench__friction": [{"coordinate": "x1", "Fc": -1.0}]}, "bench.friction[0].Fc"),
        ({"bench__friction": [{"coordinate": "x1", "mu": 1.0}]}, "bench.friction[0].mu: unknown"),
        ({"bench__friction": [{"coordinate": "x1"}]}, "bench.friction[0]: needs coordinate and Fc"),
        (
            {"bench__sensor": "encoder", "bench__sensor_coordinate": "nope"},
            "bench.sensor_coordinate: must name a coordinate",
        ),
        ({"bench__preset": "torsional"}, "bench.preset: must be 'custom' with a [model]"),
        (
            {"controller__feedforward__model": {"stifness": [1.0, 1.0]}},
            "controller.feedforward.model.stifness: not a parameter",
        ),
    ],
)
def test_keys_that_do_not_fit_the_model_are_errors(changes, needle):
    with pytest.raises(ConfigError, match=None) as info:
        load_experiment(_doc(**changes))
    assert needle in str(info.value)


def test_custom_without_model_and_torsional_relative_degree_3_are_errors():
    with pytest.raises(ConfigError, match="'custom' needs a \\[model\\] section"):
        load_experiment("ffw_P5_1kHz", ["bench.preset='custom'"])
    with pytest.raises(ConfigError, match="relative degree 1 and 2, got 3"):
        load_experiment("angle_rd2_1kHz", ["controller.feedback.relative_degree=3"])


def test_relative_degree_3_output_of_a_custom_model_validates():
    doc = _doc(controller__feedforward=None)
    doc["model"]["params"]["output"] = "last_velocity"  # relative degree 2 n - 1 = 3
    doc["controller"]["feedback"] = {"type": "funnel_r", "relative_degree": 3, "bandwidth": 200.0}
    cfg = load_experiment(doc).config
    assert cfg["controller"]["feedback"]["relative_degree"] == 3


def test_nominal_model_differs_by_the_given_parameters_only():
    from servofunnel.experiments.custom import nominal_model

    cfg = load_experiment(_doc(controller__feedforward__model={"stiffness": [21.0, 15.0]})).config
    m = nominal_model(cfg)
    assert cfg["controller"]["feedforward"]["model"] == {"stiffness": [21.0, 15.0]}
    assert m.n == 2 and m.n_out == 1


def test_cli_run_records_the_model_and_every_bench_value_with_its_source(tmp_path, capsys):
    from servofunnel.config.schema import dump_toml

    f = tmp_path / "chain.toml"
    f.write_text(dump_toml(CHAIN))
    assert (
        main(
            [
                "run",
                str(f),
                "--out",
                str(tmp_path / "r"),
                "--no-figure",
                "--set",
                "model.params.damping=[0.03, 0.03]",
            ]
        )
        == 0
    )
    run = json.loads((tmp_path / "r" / "run.json").read_text())
    assert run["config"]["model"]["params"]["damping"] == [0.03, 0.03]
    bench = run["meta"]["bench"]
    assert bench["model"] == {"value": "mass_spring_chain", "source": "experiment file"}
    assert bench["model.d1"]["value"] == 0.03 and bench["gain"]["value"] == 10.0
    assert bench["gain"]["source"] == "experiment file"
    assert bench["friction[0].coordinate"]["value"] == "x1"
    assert bench["counts_per_rev"]["source"].startswith("default")
    # the resolved file is itself a valid experiment file
    assert main(["validate", str(f), "--quiet"]) == 0
    capsys.readouterr()


def test_overrides_reach_the_custom_parts_for_studies():
    from servofunnel.experiments.custom import apply_experiment_overrides

    doc = apply_experiment_overrides(
        CHAIN, ["model.params.damping=[0.05, 0.05]", "bench.friction=[]", "rate=500.0"]
    )
    assert CHAIN["model"]["params"]["damping"] == [0.02, 0.02]  # the input is not changed
    cfg = load_experiment(doc).config
    assert cfg["model"]["params"]["damping"] == [0.05, 0.05]
    assert cfg["bench"]["friction"] == [] and cfg["rate"] == 500.0
    with pytest.raises(ConfigError, match=r"model\.params\.nosuch: not a parameter"):
        load_experiment(apply_experiment_overrides(CHAIN, ["model.params.nosuch=1"]))
    with pytest.raises(ConfigError, match="nosuch"):
        apply_experiment_overrides(CHAIN, ["nosuch=1"])


def test_a_factory_that_fails_is_one_config_error(tmp_path, monkeypatch):
    (tmp_path / "broken_models.py").write_text("raise RuntimeError('half-written module')\n")
    (tmp_path / "odd_models.py").write_text(
        "def chain(**kw):\n    raise KeyError('J9')\n\ndef notamodel(**kw):\n    return 42\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    cases = [
        ("broken_models:chain", "model.factory: importing 'broken_models' failed: RuntimeError"),
        ("odd_models:chain", "model: odd_models:chain failed: KeyError"),
        ("odd_models:notamodel", "must return a MultibodyModel, got int"),
    ]
    for factory, needle in cases:
        with pytest.raises(ConfigError) as info:
            load_experiment(_doc(model__system=None, model__factory=factory, model__params={}))
        assert needle in str(info.value)
