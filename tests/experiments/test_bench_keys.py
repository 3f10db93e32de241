"""The drive-train, friction, actuator and filter keys of [bench] (torsional preset)."""

from __future__ import annotations

import json
import math
from importlib import resources

import numpy as np
import pytest

from servofunnel.cli.main import main as cli_main
from servofunnel.experiments.build import (
    build_controller,
    experiment_text,
    load_experiment,
    simulate_experiment,
)
from servofunnel.sim.bench.presets import torsional_bench
from servofunnel.sim.simulator import Simulator

CLOSEST = json.loads(
    (resources.files("servofunnel.paper") / "data" / "calibrated_bench.json").read_text()
)["values"]
"""The closest bench of the shipped calibration (rotor on a hub, current loop, cogging)."""
ROTOR_ENCODER = {
    "rotor_fraction": 0.3,
    "hub_hz": 150.0,
    "hub_zeta": 0.05,
    "encoder": "rotor",
    "cog_amplitude": 0.2,
    "cog_periods": 48.0,
    "current_loop_hz": 800.0,
    "current_loop_zeta": 0.4,
    "Fc": 1.5,
    "Fs": 2.0,
    "vs": 0.02,
    "viscous": 0.01,
    "gain": 14.0,
    "filter": "butter2",
    "cutoff_hz": 60.0,
    "delay": 2,
}


def _toml(v: object) -> str:
    return json.dumps(v) if isinstance(v, str) else repr(v)


def _file(tmp_path, name: str, values: dict) -> str:
    text = experiment_text(name)
    head = '[bench]                # the documented digital twin'
    start = text.index(head)
    end = text.index("\n\n", start)
    keys = "\n".join(f"{k} = {_toml(v)}" for k, v in values.items())
    path = tmp_path / f"{name}.toml"
    path.write_text(text[:end] + "\n" + keys + text[end:])
    return str(path)


@pytest.mark.parametrize("values", [CLOSEST, ROTOR_ENCODER], ids=["closest", "rotor_encoder"])
def test_a_file_with_bench_keys_runs_torsional_bench_of_those_values(tmp_path, values):
    exp = load_experiment(_file(tmp_path, "combined_P6_1kHz", values))
    got = simulate_experiment(exp)
    cfg = exp.config
    # independent path: the preset called directly with the same values
    sim = Simulator(
        torsional_bench(**values),
        build_controller(cfg),
        cfg["rate"],
        stop_on_exit=cfg["stop_on_exit"],
    )
    want = sim.run(cfg["duration"], cfg["seed"])
    assert got.status == want.status
    for name in ("y", "u", "e"):
        np.testing.assert_array_equal(got[name], want[name])
    # the file's bench differs from the documented twin's (the keys were not ignored)
    doc = simulate_experiment(load_experiment(_file(tmp_path, "combined_P6_1kHz", {})))
    assert not np.array_equal(doc["u"][: len(got.t)], got["u"][: len(doc.t)])


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("bench.rotor_fraction=1.0", "bench.rotor_fraction: must be in [0, 1)"),
        ("bench.hub_hz=0", "bench.hub_hz: must be > 0"),
        ("bench.encoder='motor'", "bench.encoder: must be one of"),
        ("bench.cog_amplitude=-0.1", "bench.cog_amplitude: must be >= 0"),
        ("bench.current_loop_hz=-5", "bench.current_loop_hz: must be > 0"),
        ("bench.current_loop_zeta=1.5", "bench.current_loop_zeta: must be in (0, 1)"),
        ("bench.encoder='rotor'", "bench.encoder: 'rotor' needs bench.rotor_fraction > 0"),
    ],
)
def test_bad_bench_keys_are_one_line_naming_the_key(override, needle, capsys):
    from servofunnel.experiments.build import experiment_path

    code = cli_main(["validate", str(experiment_path("fb_P6_1kHz")), "--set", override, "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0], err


def test_an_explicit_breakaway_level_is_kept_even_at_its_default_value():
    from servofunnel.experiments.build import build_bench, experiment_path

    path = str(experiment_path("fb_P6_1kHz"))
    kept = build_bench(load_experiment(path, ["bench.Fc=1.5", "bench.Fs=2.0"]).config)
    follows = build_bench(load_experiment(path, ["bench.Fc=1.5"]).config)
    assert kept.description["Fs"]["value"] == 2.0  # was 1.5: Fs = 2.0 equals the default
    assert follows.description["Fs"] == {
        "value": 1.5, "unit": "N m", "source": "override (follows Fc)"
    }


def test_lag_and_current_loop_together_are_refused(tmp_path, capsys):
    path = _file(tmp_path, "fb_P6_1kHz", {"lag": 0.002, "current_loop_hz": 800.0})
    code = cli_main(["validate", path, "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "bench.lag: give either lag or current_loop_hz" in err[0]


def test_the_closest_bench_runs_from_a_file_on_the_cli(tmp_path, capsys):
    path = _file(tmp_path, "fb_P6_2kHz", CLOSEST)
    code = cli_main(["run", path, "--out", str(tmp_path / "run"), "--no-figure"])
    out = capsys.readouterr().out
    assert code in (0, 1) and "fb_P6_2kHz: status" in out  # 1: left the funnel (a result)
    assert math.isfinite(float(out.split("u_sum_t ")[1].split(",")[0]))
