"""The crane as a shipped experiment: the two-input crane against its exact flat inverse,
and the single-input crane refused as an ill-posed output by ``servofunnel run``."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from servofunnel.core.systems import planar_crane, planar_crane_flat
from servofunnel.experiments.build import build_reference, load_experiment, simulate_experiment


def _flat_input(cfg, t):
    ref = build_reference(cfg)
    Y = np.stack([np.asarray(ref(t, j), dtype=float).T for j in range(5)])  # (5, 2, N)
    return planar_crane_flat(planar_crane(**cfg["model"]["params"]), Y)


@pytest.mark.parametrize("rate", [1000.0, 2000.0])
def test_crane_feedforward_matches_the_exact_flat_inverse(rate):
    """u_k, held from t_k, is the flat input at t_{k+1}: exact up to rounding.

    The output's relative degree (4, 4) is the state dimension 8, so there are no internal
    dynamics and the servo-constraint solve with the reference's exact derivatives
    reproduces the flat inverse (measured: 6e-11 N at 1 kHz, 4e-11 N at 2 kHz, on peaks of
    1.45 N and 1.57 N/s^2). Shifted by one sample the difference is 4e-3 N: the test
    tells the instants apart.
    """
    exp = load_experiment("crane_ffw_1kHz", [f"rate={rate}"])
    res = simulate_experiment(exp)
    assert res.status == "ok"
    t = res.t
    u = np.asarray(res.signals["u"]).reshape(len(t), 2)
    _, _, u_exact = _flat_input(exp.config, t + 1.0 / rate)
    err = np.max(np.abs(u - u_exact.T), axis=0)
    peak = np.max(np.abs(u_exact), axis=1)
    assert np.all(err / peak < 1e-8), (err, peak)
    _, _, u_same = _flat_input(exp.config, t)
    assert np.all(np.max(np.abs(u - u_same.T), axis=0) / peak > 1e-3)
    # the load follows its reference on the (ideal, matched) bench to 0.1 % of the 1 m
    # move: the input is exact at t_{k+1} but held over the sample (0.69 mm at 1 kHz)
    assert np.max(np.abs(res.signals["e_true"])) < 1e-3


ILL_POSED = textwrap.dedent(
    """\
    name = "cart_pendulum"
    rate = 1000.0
    duration = 4.0

    [model]
    system = "cart_pendulum_crane"
    params = { mc = 1.0, ml = 0.2, rope = 0.5 }

    [reference]
    yf = 1.0
    tf = 3.0

    [bench]
    preset = "custom"
    gain = 1.0
    sensor = "ideal"
    noise_std = 0.0

    [controller.feedforward]
    f_act = 1.0
    """
)


def test_single_input_crane_is_refused_with_its_cause(tmp_path):
    path = tmp_path / "cart_pendulum.toml"
    path.write_text(ILL_POSED)
    proc = subprocess.run(
        [
            str(Path(sys.executable).parent / "servofunnel"),
            "run",
            str(path),
            "--out",
            str(tmp_path / "r"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "relative degree" in lines[0]
    assert not (tmp_path / "r").exists()
