"""The real-time loop runs the exported C step unchanged (``ExportedController``).

A simulated bench (``bench serve``, its own process) and the loop of ``servofunnel rt``
with the exported controller, 2 s at 1 kHz over UDP; then the logged measurements are
replayed through the Python controller (skipped samples caught up as the loop does):
every logged controller command is the Python controller's, bit for bit.
"""

from __future__ import annotations

import numpy as np

from tests.export.export_helpers import needs_cc
from tests.rt.rt_procs import start_bench

pytestmark = needs_cc


def test_rt_loop_runs_the_exported_step(exported, tmp_path):
    from servofunnel.export.native import ExportedController
    from servofunnel.rt.log import load_log
    from servofunnel.rt.loop import run_controller

    ex = exported("combined_P6_1kHz")
    ctrl = ExportedController(ex.directory, ex.library)
    bench, port = start_bench(tmp_path / "twin", "--duration", "2")
    try:
        run_controller(ctrl, 1000.0, 2.0, ("127.0.0.1", port), tmp_path / "rt")
    finally:
        bench.wait(30)
    log = load_log(tmp_path / "rt")
    seq = np.asarray(log["seq"]).astype(int)
    y, u_ctrl = np.asarray(log["y"], float), np.asarray(log["u_ctrl"], float)
    handled = np.isfinite(u_ctrl) & (seq >= 0)
    assert handled.sum() > 1500, log.status
    py = ex.python_controller()
    py.reset(0.0, ex.dt)
    k_next = 0
    for k, yk, uk in zip(seq[handled], y[handled], u_ctrl[handled], strict=True):
        for _ in range(k - k_next):  # a skipped sample: the loop advances the feedforward
            py.feedforward.step()
        k_next = k + 1
        assert py.step(k * ex.dt, np.array([yk]))[0] == uk, k


def test_rt_command_runs_the_exported_package(exported, tmp_path):
    """``servofunnel rt FILE --exported DIR``: the same loop, the C step, a complete run."""
    from servofunnel.rt.log import load_log
    from tests.rt.rt_procs import start_rt

    ex = exported("combined_P6_1kHz")
    bench, port = start_bench(tmp_path / "twin", "--duration", "1")
    try:
        rt = start_rt(tmp_path / "rt", port, "--duration", "1", "--exported", str(ex.directory))
        out, _ = rt.communicate(timeout=120)
    finally:
        bench.wait(30)
    assert rt.returncode == 0, out
    log = load_log(tmp_path / "rt")
    assert log.status == "ok" and len(log.t) == 1001, (log.status, len(log.t))
    assert log.meta["controller_code"] == str(ex.directory)


def test_rt_refuses_a_package_exported_for_another_rate(exported, tmp_path):
    import subprocess
    import sys

    ex = exported("combined_P6_1kHz")
    p = subprocess.run(
        [sys.executable, "-m", "servofunnel.cli.rt", "rt", "combined_P6_2kHz", "--bench",
         "udp://127.0.0.1:9", "--out", str(tmp_path / "rt"), "--exported", str(ex.directory)],
        capture_output=True, text=True, timeout=120,
    )
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "exported for a period of 0.001 s" in lines[0], p.stderr
    assert not (tmp_path / "rt").exists()
