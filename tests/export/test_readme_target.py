"""The README's "Run it on your bench's target" commands run as written, and do what it says."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.export.export_helpers import needs_cc

README = Path(__file__).resolve().parents[2] / "README.md"
pytestmark = needs_cc


def _block() -> str:
    text = README.read_text()
    start = text.index("## Run it on your bench's target")
    end = text.find("\n## ", start + 1)
    return re.findall(r"```sh\n(.*?)```", text[start:end], flags=re.S)[0]


@pytest.mark.skipif(
    shutil.which("make") is None or shutil.which("cmake") is None, reason="needs make and cmake"
)
def test_readme_target_commands_run(tmp_path):
    pytest.importorskip("fmpy", reason="fmpy (test extra) is not installed")
    import pandas as pd
    from fmpy.validation import validate_fmu

    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    for line in _block().splitlines():
        cmd = line.split("  #")[0].strip()
        if not cmd:
            continue
        p = subprocess.run(cmd, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True)
        assert p.returncode == 0, f"{cmd}: {p.stdout}\n{p.stderr}"
    pkg = tmp_path / "target" / "p6"
    for f in ("libsfc.a", "libsfc.so", "replay", "build/libsfc.a", "build/libsfc.so"):
        assert (pkg / f).exists(), f
    for f in ("sfc_controller.fmu", "sfc_twin.fmu"):
        assert validate_fmu(str(pkg / "fmu" / f)) == []
    run = pd.read_parquet(tmp_path / "runs" / "p6" / "timeseries.parquet")
    out = pd.read_csv(tmp_path / "u.csv")
    assert len(out) == len(run) == 15001
    assert np.max(np.abs(out["u"].to_numpy() - run["u"].to_numpy())) < 1e-12
    assert (out["status"] == 0).all()
