"""The README's non-minimum-phase section: its commands run and the refusal it names holds."""

from __future__ import annotations

import json
import re
import subprocess

from tests.test_readme import _env, _run_lines, _section


def test_readme_non_minimum_phase_commands_run(tmp_path):
    sec = _section("## Non-minimum-phase outputs")
    _run_lines(re.findall(r"```sh\n(.*?)```", sec, flags=re.S)[0], tmp_path)
    for name in ("nmp", "nmp_pre", "arm"):
        run = json.loads((tmp_path / "runs" / name / "run.json").read_text())
        assert run["status"] == "ok"
    cmd = (
        "servofunnel run nmp_combined_lam2_1kHz --out runs/fwd --no-figure "
        "--set controller.feedforward.mode=online"
    )
    p = subprocess.run(cmd, shell=True, cwd=tmp_path, env=_env(), capture_output=True, text=True)
    assert p.returncode == 2 and "output_lambda: 2 > 1 gives a non-minimum-phase" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
