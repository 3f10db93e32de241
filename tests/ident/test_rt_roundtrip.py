"""Round trip: ``rt`` against ``bench serve`` (a non-preset bench) -> ``identify`` on the
real-time log -> ``run`` with the identified bench reproduces the log's output."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from servofunnel.ident import identify, load_record, nrmse

EXP = "excite_torque_multisine_1kHz"
TRUE = {"I1": 0.15, "I2": 0.11, "k": 36.0, "d": 0.02, "Fc": 1.6, "delay": 2}
SETS = [a for k, v in TRUE.items() for a in ("--set", f"bench.{k}={v}")]


def _cli(*args, **kw):
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    return subprocess.run(
        ["servofunnel", *args], capture_output=True, text=True, env=env, timeout=600, **kw
    )


def test_rt_identify_run_round_trip(tmp_path):
    duration = ["--duration", "10"]
    port_file = tmp_path / "twin.port"
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    serve = subprocess.Popen(
        ["servofunnel", "bench", "serve", EXP, *SETS, "--out", str(tmp_path / "twin"),
         "--port-file", str(port_file), *duration,
         # the product's 0.1 s watchdog is not under test here: a shared machine can
         # stall the controller for longer (CI did, 143 ms) and the run would end early
         "--watchdog", "1.0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    try:
        for _ in range(600):
            if port_file.exists() and port_file.read_text().strip():
                break
            if serve.poll() is not None:
                pytest.fail("bench serve ended: " + serve.stdout.read())
            time.sleep(0.1)
        rt = _cli("rt", EXP, "--bench", port_file.read_text().strip(), "--out",
                  str(tmp_path / "rt"), *duration)  # fmt: skip
        assert rt.returncode == 0, rt.stdout + rt.stderr
    finally:
        serve.wait(timeout=60)
    res = identify(
        [tmp_path / "rt"], "I1,I2,k,d,friction.Fc,delay", out=tmp_path / "fit", figure=False
    )
    e = res.estimates
    for name in ("I1", "I2", "k", "d"):
        assert abs(e[name] - TRUE[name]) <= 0.02 * TRUE[name], (name, e[name])
    assert abs(e["friction.Fc"] - TRUE["Fc"]) <= 0.05 * TRUE["Fc"]
    assert e["delay"] == 2
    # run the experiment with the identified bench, and with the true one
    text = _cli("experiments", "--copy", EXP).stdout
    head = text[: text.index("[bench]")] + text[text.index("[controller") :]
    (tmp_path / "mine.toml").write_text(head + "\n" + (tmp_path / "fit" / "bench.toml").read_text())
    for name, args in (("check", [str(tmp_path / "mine.toml")]), ("true", [EXP, *SETS])):
        p = _cli("run", *args, "--out", str(tmp_path / name), "--no-figure", "--set", "duration=10")
        assert p.returncode == 0, p.stdout + p.stderr
    log = load_record(tmp_path / "rt")
    fitted = nrmse(log.y, load_record(tmp_path / "check").y)
    true = nrmse(log.y, load_record(tmp_path / "true").y)
    assert fitted <= 1.2 * true, (fitted, true)
