"""End to end: ``bench serve`` and ``rt`` as separate processes on 127.0.0.1 at 1 kHz.

Compared with the offline simulation of the same experiment (same bench, seed, rate):

* exactly, where nothing can differ: the bench's ground truth is replayed from the
  commands it logged as applied (a fresh twin fed those inputs gives bit-equal outputs),
  every accepted command equals what the controller sent for that sample, and up to the
  first held sample the tracking error equals the simulation's bit for bit;
* within a tolerance afterwards. The only source of difference is timing: a command that
  reaches the bench after the next sample instant is not used, the bench holds the last
  one (zero-order hold) and the trajectories separate. The funnel feedback pulls both
  back, so the difference stays below the funnel radius: documented tolerance
  ``max |e_rt - e_sim| < c`` (``c = 0.3 rad/s``, the funnel's floor) and RMS below
  0.05 rad/s (seen on this shared 2-core VM with ~10 % held samples: max 0.1-0.2, RMS
  0.016). It grows with the number of held samples; the exact checks above hold
  regardless. Timing numbers themselves are never asserted.
"""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.experiments.build import build_bench, load_experiment, simulate_experiment
from servofunnel.rt.log import load_log
from servofunnel.sim.twin import BenchTwin
from tests.rt.rt_procs import EXP, start_bench, start_rt

DUR = 3.0


def finish(p, timeout=60):
    out, _ = p.communicate(timeout=timeout)
    return p.returncode, out


@pytest.mark.parametrize("cycle", ["fast", "python"])
def test_end_to_end_matches_offline_simulation(tmp_path, cycle):
    bench, port = start_bench(tmp_path / "bench", "--duration", str(DUR))
    extra = ["--no-fast-path"] if cycle == "python" else []
    ctrl = start_rt(tmp_path / "ctrl", port, "--duration", str(DUR), *extra)
    rc_c, out_c = finish(ctrl)
    rc_b, out_b = finish(bench)
    assert rc_c == 0, out_c
    assert rc_b == 0, out_b
    assert "controller timing" in out_c and "missed deadlines" in out_c
    # how the loop waited is reported: the count of measurements caught while polling
    # (a count, never asserted against a time)
    import re

    wait = re.search(r"wait: select until 100 us .* (\d+) of (\d+) measurements arrived", out_c)
    assert wait and int(wait[1]) <= int(wait[2]), out_c
    assert "helper threads (log writer): SCHED_FIFO" in out_c or "not permitted" in out_c
    # the controller's nominal cycles ran in its C fast path (the checks below hold for it)
    if cycle == "fast":
        fast = re.search(r"cycle: C fast path \((\d+) of (\d+) measurements handled in C", out_c)
        assert fast and 0 < int(fast[1]) <= int(fast[2]), out_c
    else:  # rt --no-fast-path: every measurement through the Python path, same results
        assert "cycle: Python (fast path off)" in out_c, out_c
    b, c = load_log(tmp_path / "bench"), load_log(tmp_path / "ctrl")
    n = round(DUR * 1000) + 1
    assert len(b) == n and b.status == "ok"
    assert c.status == "ok" and len(c) + c.meta["counters"]["skipped"] == n
    assert {"rt.compute_us", "rt.latency_us", "rt.lateness_us", "rt.missed"} <= set(c.names)

    exp = load_experiment(EXP, [f"duration={DUR}"])
    sim = simulate_experiment(exp)
    assert sim.status == "ok" and len(sim) == n

    # 1. the bench's ground truth is exactly the twin driven by the commands it applied
    twin = BenchTwin(build_bench(exp.config), exp.rate)
    twin.reset(exp.config["seed"], duration=DUR + 1)
    y_replay = np.empty(n)
    for k in range(n):
        twin.apply(np.array([b.u[k]]))
        y_replay[k] = twin.truth["y_true"][0]
    assert np.array_equal(y_replay, b.y_true)

    # 2. every command the bench accepted is the one the controller sent for that sample
    sent = dict(zip(c.seq.astype(int), c.u))
    accepted = b.held == 0
    assert accepted.sum() > 0.5 * n
    assert all(sent[int(k)] == u for k, u in zip(b.seq[accepted], b.u[accepted]))

    # 2b. the controller's outputs are its law applied to the measurements the bench sent
    from servofunnel.experiments.build import build_controller

    fresh = build_controller(exp.config)
    fresh.reset(0.0, 1e-3)
    last = -1
    for k, u in zip(c.seq.astype(int), c.u_ctrl):
        for _ in range(k - last - 1):  # skipped samples: the feedforward still advances
            fresh.feedforward.step()
        last = k
        assert fresh.step(k * 1e-3, np.array([b.y[k]]))[0] == u

    # 3. bit-equal with the offline simulation until the first held sample
    held = np.flatnonzero(b.held)
    k0 = held[0] if held.size else n
    assert np.array_equal(b.y_true[:k0], sim.y_true[:k0])
    assert np.array_equal(b.y[:k0], sim.y[:k0])

    # 4. within the documented tolerance overall
    d = b.y_true - sim.y_true
    assert np.max(np.abs(d)) < 0.3
    assert np.sqrt(np.mean(d**2)) < 0.05
    assert not np.any(c.outside)


def test_self_clocked_against_polled_bench(tmp_path):
    bench, port = start_bench(tmp_path / "bench", "--duration", "1.5", "--polled")
    ctrl = start_rt(tmp_path / "ctrl", port, "--duration", "1.5", "--self-clocked")
    rc_c, out_c = finish(ctrl)
    rc_b, out_b = finish(bench)
    assert rc_c == 0, out_c
    assert rc_b == 0, out_b
    b, c = load_log(tmp_path / "bench"), load_log(tmp_path / "ctrl")
    assert c.status == "ok" and len(c) > 750
    accepted = b.held == 0
    sent = dict(zip(c.seq.astype(int), c.u))
    assert all(sent[int(k)] == u for k, u in zip(b.seq[accepted], b.u[accepted]))
    # the controller's samples lie on the grid t_k = k dt and answer the bench's own t
    assert np.array_equal(c.t, c.seq * 1e-3) and np.allclose(c.t_bench, c.t)


def test_show_reads_the_controller_log(tmp_path):
    from servofunnel.experiments.build import show_run

    bench, port = start_bench(tmp_path / "bench", "--duration", "0.5")
    ctrl = start_rt(tmp_path / "ctrl", port, "--duration", "0.5")
    assert finish(ctrl)[0] == 0 and finish(bench)[0] == 0
    text = show_run(tmp_path / "ctrl")
    assert "status: ok" in text and "e_sum_t" in text
