"""The README section 'Fit the twin to your bench' runs as written, and its numbers hold."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"
TITLE = "## Fit the twin to your bench"


def _section() -> str:
    text = README.read_text()
    start = text.index(TITLE)
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else None]


def test_fit_the_twin_section_runs(tmp_path):
    sec = _section()
    block = re.findall(r"```sh\n(.*?)```", sec, flags=re.S)[0]
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    p = subprocess.run(
        ["sh", "-e", "-c", block], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert p.returncode == 0, p.stdout + p.stderr
    info = json.loads((tmp_path / "runs" / "fit" / "run.json").read_text())
    est = info["estimates"]
    true = {"I1": 0.15, "I2": 0.11, "k": 36.0, "d": 0.02, "friction.Fc": 1.6}
    for name, v in true.items():
        assert abs(est[name] - v) <= 0.05 * v, (name, est[name])
    assert est["delay"] == 2
    assert info["status"] == "ok", info["flags"]
    cfg = json.loads((tmp_path / "runs" / "check" / "run.json").read_text())["config"]
    assert cfg["bench"]["I1"] == est["I1"] and cfg["bench"]["delay"] == 2
    # the error example prints exactly the line shown
    cmd, line = re.findall(r"```text\n\$ (.*?)\n(.*?)\n```", sec, flags=re.S)[0]
    p = subprocess.run(cmd, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stderr.strip() == line.strip()
