"""Every Python example in the README runs (and its assertions hold)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_examples():
    assert BLOCKS, "README has no python example"


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_example_runs(code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(README), "exec"), {"__name__": "__readme__"})


def _section(title: str) -> str:
    text = README.read_text()
    start = text.index(title)
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else None]


def _env() -> dict[str, str]:
    import os
    import sys

    return dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")


def _run_lines(block: str, cwd: Path) -> list[str]:
    """Run each command line of a shell block (comments stripped); all must exit 0."""
    import subprocess

    outs = []
    for line in block.splitlines():
        cmd = line.split("#")[0].strip()
        if cmd:
            p = subprocess.run(cmd, shell=True, cwd=cwd, env=_env(), capture_output=True, text=True)
            assert p.returncode == 0, f"{cmd}: {p.stderr}"
            outs.append(p.stdout)
    return outs


def test_readme_experiment_commands_run(tmp_path):
    """The shell block of 'Running experiments' runs as written, and its error example holds."""
    import subprocess

    sec = _section("## Running experiments")
    _run_lines(re.findall(r"```sh\n(.*?)```", sec, flags=re.S)[0], tmp_path)
    env = _env()
    assert (tmp_path / "runs" / "mine" / "run.json").exists()
    example = re.findall(r"```text\n\$ (.*?)\n(.*?)\n```", sec, flags=re.S)[0]
    p = subprocess.run(
        example[0], shell=True, cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert p.returncode == 2
    assert p.stderr.strip() == example[1].strip()


def test_readme_beyond_the_paper_commands_run(tmp_path):
    block = re.findall(r"```sh\n(.*?)```", _section("## Beyond the paper"), flags=re.S)[0]
    for out in _run_lines(block, tmp_path):
        assert "status ok" in out, out


def test_readme_realtime_commands_run(tmp_path):
    """The real-time block runs as one script: twin in the background, controller, show."""
    import os
    import subprocess
    import sys

    block = re.findall(r"```sh\n(.*?)```", _section("## On a real bench"), flags=re.S)[0]
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    script = "\n".join(line.split("#")[0] for line in block.splitlines())
    p = subprocess.run(
        ["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 0, p.stderr
    shown = p.stdout[p.stdout.index("(real-time log)") :]  # what `show` printed
    status = re.search(r"^status: (\w+)", shown, flags=re.M).group(1)
    samples = int(re.search(r"^samples: (\d+)", shown, flags=re.M).group(1))
    assert status == "ok" and samples == 3001, p.stdout


def test_readme_after_make_demo_commands_run():
    """The commands 'after make demo' start the CLI from the virtual environment."""
    import subprocess

    root = README.parent
    sec = _section("## Two commands")
    blocks = re.findall(r"```sh\n(.*?)```", sec, flags=re.S)
    block = next(b for b in blocks if ".venv/bin" in b)
    venv = root / ".venv" / "bin"
    if not (venv / "servofunnel").exists():
        pytest.skip("no .venv in the checkout (installed elsewhere)")
    p = subprocess.run(["bash", "-c", block], cwd=root, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "combined_P6_1kHz" in p.stdout  # the listing by path
    assert "usage: servofunnel" in p.stdout  # --help after activating


def test_readme_own_system_file_runs(tmp_path):
    """The custom-model file of the README validates and runs with status ok."""

    sec = _section("## Your own system in an experiment file")
    (tmp_path / "chain2.toml").write_text(re.findall(r"```toml\n(.*?)```", sec, flags=re.S)[0])
    _run_lines(re.findall(r"```sh\n(.*?)```", sec, flags=re.S)[0], tmp_path)
    run = json.loads((tmp_path / "runs" / "chain2" / "run.json").read_text())
    assert run["status"] == "ok"
    assert run["config"]["model"]["params"]["damping"] == [0.03, 0.03]
    assert run["meta"]["bench"]["friction[0].Fc"]["value"] == 0.1
