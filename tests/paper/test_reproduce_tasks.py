"""The reproduction's tasks: the sensitivity fast path, figure jobs drawn anywhere."""

from __future__ import annotations

import pickle
from concurrent.futures import Future

import numpy as np
import pytest

from servofunnel.paper import figures as plots
from servofunnel.paper.findings import PAPER_RUNS, evaluate_findings
from servofunnel.paper.pool import _work, sensitivity_task
from servofunnel.paper.reproduce import _draw_here_or_there, _paper_seed
from servofunnel.sim.results import Result


def test_sensitivity_task_equals_the_experiments_with_bench_overrides():
    """One setting through the rebound simulators gives the findings of the shipped files."""
    seed = _paper_seed()
    fast, wall = sensitivity_task({"Fc": 1.0}, seed)
    runs = {n: _work((n, ("bench.Fc=1.0",), None))[0] for n in PAPER_RUNS}
    slow = evaluate_findings(runs)
    assert wall > 0
    assert [f.holds for f in fast] == [f.holds for f in slow]
    assert [f.evidence for f in fast] == [f.evidence for f in slow]  # the numbers too


def _chatter(n: int = 30001) -> Result:
    t = np.linspace(0.0, 15.0, n)
    e = 0.1 * np.sin(t) + 0.05 * (-1.0) ** np.arange(n)  # chatters every sample
    e[n // 2 + 7] = 0.9  # one spike inside a bin
    psi = 1.0 + 0 * t
    return Result(t, {"u": e, "y": t, "y_ref": t, "e": e, "psi": psi}, meta={"group": "g"})


def test_group_figure_decimates_but_keeps_every_extreme():
    res = _chatter()
    fig = plots.group_figure({"a": res})
    ax_e = fig.axes[2]
    line = ax_e.lines[0]
    y = np.asarray(line.get_ydata())
    assert 0 < y.size <= plots.MAX_POINTS
    assert y.max() == 0.9 and y.min() == res["e"].min()
    # the chatter stays visible: both signs survive in (nearly) every bin
    assert np.mean(np.diff(y) != 0) > 0.9
    for ln in fig.axes[1].lines:  # the reference too
        assert np.asarray(ln.get_ydata()).size <= plots.MAX_POINTS
    plots._plt().close(fig)


def test_figure_jobs_pickle_and_name_every_figure(tmp_path):
    res = {"fb_P1_2kHz": _chatter(2001), "x": _chatter(2001)}
    jobs = plots.figure_jobs(res)
    assert [k for k, _, _ in jobs] == ["group_g", "performance_transient", "performance_stationary"]
    job = pickle.loads(pickle.dumps(jobs[0]))
    png = plots.draw_job(job, tmp_path)
    assert png == tmp_path / "group_g.png" and png.read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "group_g.pdf").read_bytes()[:5] == b"%PDF-"
    assert not list(tmp_path.glob(".*.tmp"))


def test_figures_still_queued_are_drawn_here_the_others_collected(tmp_path):
    res = {"x": _chatter(2001)}
    job = plots.figure_jobs(res)[0]
    jobs = [(f"k{i}", job[1], job[2]) for i in range(3)]
    queued, done, failed = Future(), Future(), Future()
    done.set_result(tmp_path / "from_a_worker.png")
    got = _draw_here_or_there(jobs[:2], [done, queued], tmp_path)
    assert got == {"k0": tmp_path / "from_a_worker.png", "k1": tmp_path / "k1.png"}
    assert list(got) == ["k0", "k1"] and queued.cancelled()
    assert (tmp_path / "k1.png").is_file() and not (tmp_path / "k0.png").exists()
    failed.set_running_or_notify_cancel()  # running on a worker: cannot be taken back
    failed.set_exception(ValueError("boom"))
    with pytest.raises(RuntimeError, match="figure k2 failed: ValueError: boom"):
        _draw_here_or_there(jobs[2:], [failed], tmp_path)
