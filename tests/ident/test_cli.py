"""``servofunnel identify``: bad input is one line on stderr with exit 2, nothing written."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from servofunnel.cli.main import main


@pytest.fixture
def csv(tmp_path):
    t = np.arange(2000) * 1e-3
    f = tmp_path / "log.csv"
    pd.DataFrame({"time": t, "cmd": 0.1 * np.sin(5 * t), "vel": np.cos(t)}).to_csv(f, index=False)
    return f


@pytest.mark.parametrize(
    "args, message",
    [
        (["--params", "I1,mass"], "--params: unknown parameter 'mass'"),
        (["--params", "I1"], "no column 't' for the time"),
        (["--params", "I1", "--columns", "x=time"], "--columns: expected t=NAME"),
        (
            [
                "--params",
                "I1",
                "--columns",
                "t=time",
                "--columns",
                "u=cmd",
                "--columns",
                "y=vel",
                "--bounds",
                "I1=1:2",
            ],
            "--init I1: initial value 0.136 outside its bounds [1, 2]",
        ),
        (["--params", "I1", "--init", "I1=abc"], "--init I1: expected a number"),
        (["--params", "I1", "--smoothing", "x"], "--smoothing: expected numbers"),
        (["--params", "I1", "--bench", "nofile.toml"], "--bench: no such file"),
    ],
)
def test_bad_input_one_line_exit_2(csv, tmp_path, capsys, args, message):
    out = tmp_path / "out"
    rc = main(["identify", str(csv), "--out", str(out), *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("servofunnel: error: ")
    assert message in err
    assert not out.exists()


def test_missing_run(tmp_path, capsys):
    rc = main(["identify", str(tmp_path / "nope"), "--params", "I1", "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "no such run directory or file" in capsys.readouterr().err
