"""Experiment files: validation, the CLI's one-line errors, run outputs."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from servofunnel.cli.main import main
from servofunnel.experiments.build import (
    build_controller,
    experiment_path,
    list_experiments,
    load_experiment,
)
from servofunnel.sim.metrics import paper_metrics

SHIPPED = [name for name, _ in list_experiments()]


def test_the_paper_runs_are_all_shipped():
    want = {f"ffw_P{i}_1kHz" for i in range(1, 6)} | {f"fb_P{i}_2kHz" for i in range(1, 6)}
    want |= {"fb_P6_1kHz", "fb_P6_2kHz", "combined_P6_1kHz", "combined_P6_2kHz"}
    assert want <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_files_validate_and_build(name):
    exp = load_experiment(experiment_path(name))
    assert exp.name == name
    ctrl = build_controller(exp.config)
    assert ctrl.m == (2 if name.startswith("crane") else 1)  # the crane: load (x, y)


def _cli(args, capsys):
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("bench.I1=-1", "bench.I1: must be > 0"),
        ("rate=0", "rate: must be in (0, 1000000], got 0.0"),
        ("controller.feedback.funnel.c=0", "controller.feedback.funnel.c: must be > 0"),
        ("bench.sensor='laser'", "bench.sensor: must be one of"),
        ("bench.nosuch=1", "bench.nosuch: unknown key"),
        ("rate='fast'", "rate: expected a number"),
    ],
)
def test_bad_fields_give_one_line_and_exit_2(override, needle, capsys):
    path = str(experiment_path("combined_P6_1kHz"))
    code, _, err = _cli(["validate", path, "--set", override, "--quiet"], capsys)
    assert code == 2
    assert needle in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_unknown_key_in_file_names_it(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text('rate = 1000.0\n[controller.feedbak]\ntype = "funnel"\n')
    code, _, err = _cli(["validate", str(f)], capsys)
    assert code == 2 and "controller.feedbak: unknown key" in err


def test_missing_file_is_exit_2(capsys):
    code, _, err = _cli(["run", "/nonexistent.toml", "--out", "/tmp/x"], capsys)
    assert code == 2 and err.count("\n") == 1


def test_cli_process_exit_status_and_no_traceback(tmp_path):
    path = str(experiment_path("combined_P6_1kHz"))
    p = subprocess.run(
        [sys.executable, "-m", "servofunnel.cli", "validate", path, "--set", "bench.delay=-1"],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2
    assert p.stderr.strip().startswith("servofunnel: error:")
    assert "bench.delay" in p.stderr and "Traceback" not in p.stderr


def test_run_writes_outputs_and_metrics_match_timeseries(tmp_path, capsys):
    out = tmp_path / "run"
    path = str(experiment_path("combined_P6_1kHz"))
    code, _, _ = _cli(["run", path, "--out", str(out), "--set", "duration=12.0"], capsys)
    assert code == 0
    for f in ("timeseries.parquet", "run.json", "figure.png", "_COMPLETE"):
        assert (out / f).exists(), f
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "ok"
    assert set(info["metrics"]) == {"u_sum_t", "e_sum_t", "sigma2_u_s", "e_sum_s"}
    assert info["config"]["duration"] == 12.0
    tab = pq.read_table(out / "timeseries.parquet").to_pandas()
    for col in ("t", "y", "y_true", "y_ref", "e", "psi", "u", "u_ffw", "u_fb"):
        assert col in tab.columns
    m = paper_metrics(
        tab["t"].to_numpy(),
        tab["u"].to_numpy(),
        tab["e"].to_numpy(),
        transient=(0.0, 10.0),
        stationary=(10.0, 15.0),
    )
    for k, v in m.items():
        assert v == pytest.approx(info["metrics"][k], rel=1e-12), k
    code, shown, _ = _cli(["show", str(out)], capsys)
    assert code == 0 and "status: ok" in shown and "e_sum_s" in shown


def test_table_and_online_feedforward_agree_at_same_rate():
    """The paper's 2 kHz lookup table equals the online solver on the same grid."""
    from servofunnel.experiments.build import simulate_experiment

    base = str(experiment_path("combined_P6_2kHz"))
    a = simulate_experiment(load_experiment(base, ["duration=3.0"]))
    b = simulate_experiment(
        load_experiment(base, ["duration=3.0", "controller.feedforward.mode='online'"])
    )
    np.testing.assert_allclose(a.u_ffw, b.u_ffw, rtol=0, atol=1e-12)


def test_metric_windows_are_derived_from_the_run_or_checked_against_it(tmp_path, capsys):
    """Issue 20: a 3 s run has finite stationary metrics; a window after the run is refused."""
    exp = load_experiment("ffw_P5_1kHz", ["duration=3.0"])
    assert exp.config["transient"] == [0.0, 2.0] and exp.config["stationary"] == [2.0, 3.0]
    paper = load_experiment("ffw_P5_1kHz")
    assert paper.config["transient"] == [0.0, 10.0] and paper.config["stationary"] == [10.0, 15.0]
    code, out, err = _cli(["run", "ffw_P5_1kHz", "--out", str(tmp_path / "r"), "--no-figure",
                           "--set", "duration=3.0"], capsys)
    assert code == 0 and "nan" not in out and "warning" not in err
    code, _, err = _cli(["validate", "ffw_P5_1kHz", "--set", "duration=3.0",
                         "--set", "stationary=[10.0, 15.0]"], capsys)
    assert code == 2 and "stationary: [10, 15] s starts after the run" in err
