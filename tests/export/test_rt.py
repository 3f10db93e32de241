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
