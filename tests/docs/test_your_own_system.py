"""docs/your-own-system.md runs as written: its Python blocks in order in one namespace,
its TOML blocks saved as the files the text names, its shell blocks line by line."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

from servofunnel.experiments.build import experiment_path

DOC = Path(__file__).resolve().parents[2] / "docs" / "your-own-system.md"
BLOCK = re.compile(r"```(python|toml|sh)\n(.*?)```", flags=re.S)


def _env() -> dict[str, str]:
    return dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")


def test_the_guide_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    text = DOC.read_text()
    blocks = BLOCK.findall(text)
    assert [k for k, _ in blocks].count("python") >= 4
    tomls = iter(["three_mass.toml", "study.toml"])
    ns: dict = {"__name__": "__guide__"}
    outs = []
    for kind, body in blocks:
        if kind == "python":
            exec(compile(body, str(DOC), "exec"), ns)
        elif kind == "toml":
            (tmp_path / next(tomls)).write_text(body)
        else:
            for line in body.splitlines():
                cmd = line.split("#")[0].strip()
                if cmd:
                    p = subprocess.run(
                        cmd, shell=True, cwd=tmp_path, env=_env(), capture_output=True, text=True
                    )
                    assert p.returncode == 0, f"{cmd}: {p.stderr}"
                    outs.append(p.stdout)
    run = json.loads((tmp_path / "runs" / "three_mass" / "run.json").read_text())
    assert run["status"] == "ok"
    assert run["config"]["model"]["system"] == "three_mass_chain"
    assert run["meta"]["bench"]["friction[0].Fc"]["value"] == 0.5
    assert run["meta"]["feedforward_estimate"]["error_estimate_max"] > 0  # the text says so
    report = outs[-1]
    assert "| 0.00179 | 2 | 1 |" in report  # the file's scale held for both seeds
    assert "| 0.0286 | 2 | 0 |" in report


def test_the_guides_experiment_file_is_the_shipped_one():
    body = next(b for k, b in BLOCK.findall(DOC.read_text()) if k == "toml")
    assert body == Path(experiment_path("three_mass_rd3_1kHz")).read_text()


def test_the_guide_cites_nothing_users_do_not_have():
    text = DOC.read_text()
    for word in ("SPEC", "shared/", "ARCHITECTURE", "experiment-file.md"):
        assert word not in text
