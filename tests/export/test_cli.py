"""``servofunnel export``: writes the package; a bad input is one line on stderr, exit 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "servofunnel.cli", "export", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
    )


def test_export_writes_the_package(tmp_path):
    p = _cli("combined_P6_1kHz", "--out", str(tmp_path / "pkg"), "--prefix", "p6", "--u-max", "2")
    assert p.returncode == 0, p.stderr
    assert "wrote" in p.stdout
    man = json.loads((tmp_path / "pkg" / "manifest.json").read_text())
    assert man["prefix"] == "p6" and man["defaults"]["u_max"] == 2.0
    assert man["feedforward"] == "online" and man["feedback"] == "funnel"
    header = (tmp_path / "pkg" / "p6.h").read_text()
    for api in ("p6_init(", "p6_reset(", "p6_step(", "p6_default_params(", "P6_NLOG"):
        assert api in header


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--prefix", "Bad"], "--prefix: must be a lower-case C identifier"),
        (["--u-max", "-1"], "--u-max: must be > 0"),
        (["--on-fault", "explode"], "--on-fault: invalid choice"),
        (["--set", "controller.feedback.funnel.c=-1"], "controller.feedback.funnel.c"),
    ],
)
def test_bad_options_are_one_line_exit_2(tmp_path, args, message):
    p = _cli("combined_P6_1kHz", "--out", str(tmp_path / "x"), *args)
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and message in p.stderr, p.stderr
    assert "Traceback" not in p.stderr


def test_unexportable_and_unwritable_are_one_line_exit_2(tmp_path):
    p = _cli("learning_ffw1_1kHz", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "only TwoDOFController" in p.stderr
    assert p.stderr.count("\n") == 1
    (tmp_path / "file").write_text("")
    p = _cli("combined_P6_1kHz", "--out", str(tmp_path / "file"))
    assert p.returncode == 2 and "--out: cannot create the directory" in p.stderr, p.stderr
    p = _cli("no_such_experiment", "--out", str(tmp_path / "y"))
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
