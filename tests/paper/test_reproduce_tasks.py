"""The reproduction's tasks: the sensitivity fast path, figure jobs drawn anywhere."""

from __future__ import annotations

import os
import pickle
import threading
import time
from concurrent.futures import Future

import numpy as np
import pytest

from servofunnel.paper import figures as plots
from servofunnel.paper.findings import PAPER_RUNS, evaluate_findings
from servofunnel.paper.pool import JobQueue, RunPool, _work, sensitivity_task
from servofunnel.paper.reproduce import _paper_seed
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


def _where(tag: str) -> tuple[str, int]:
    return tag, os.getpid()


def _wait_for(path: str) -> int:
    while not os.path.exists(path):  # released by the test, not by a clock
        time.sleep(0.01)
    return os.getpid()


def _until_taken(pool: RunPool, queue: JobQueue) -> None:
    """Wait until no job is queued (a state, not a time: the limit only ends a hang)."""
    with pool.changed:
        for _ in range(600):
            if not len(queue):
                return
            pool.changed.wait(0.1)
    raise AssertionError(f"{len(queue)} job(s) never taken")


def test_job_queue_without_workers_is_taken_from_the_back(tmp_path):
    pool = RunPool(1)
    queue = JobQueue(pool)
    for k in ("a", "b", "c"):
        queue.put(k, _where, k)
    assert len(queue) == 3
    assert queue.take()[0] == "c"
    assert queue.take(keep=2) is None and len(queue) == 2  # the last two are left
    assert queue.take(keep=1)[0] == "b"
    got = queue.collect()  # what is left runs here
    assert got == {"a": ("a", os.getpid())} and len(queue) == 0
    queue.put("bad", _wait_for, None)
    with pytest.raises(RuntimeError, match="bad failed: TypeError"):
        queue.collect()


def test_job_queue_feeds_the_workers_only_when_they_run_dry(tmp_path):
    release = str(tmp_path / "go")
    pool = RunPool(2)
    queue = JobQueue(pool)
    try:
        busy = [pool.submit_call(_wait_for, release) for _ in range(3)]  # 2 running, 1 queued
        queue.put("first", _where, "first")
        assert queue.take()[0] == "first"  # never handed to a worker: none ran dry
        for k in ("x", "y", "z"):
            queue.put(k, _where, k)
        assert len(queue) == 3
        open(release, "w").close()
        assert all(f.result() != os.getpid() for f in busy)
        _until_taken(pool, queue)  # the idle workers take the queued jobs
        got = queue.collect()
    finally:
        queue.close()
        pool.shutdown()
    assert sorted(got) == ["x", "y", "z"]
    assert all(pid != os.getpid() for _, pid in got.values())  # drawn by the workers


def test_the_late_figures_leave_the_last_jobs_to_the_workers(tmp_path, monkeypatch):
    """While a late figure is to come, this process takes all but ``reserve`` jobs."""
    import servofunnel.paper.reproduce as rep

    pool = RunPool(1)
    queue = JobQueue(pool)
    order: list[str] = []

    def job(k: str) -> str:
        order.append(k)
        return k

    monkeypatch.setattr(rep, "_side_task", lambda side, figdir: order.append("side") or {})
    for k in ("k0", "k1", "k2", "k3"):
        queue.put(k, job, k)
    side: Future = Future()

    def side_arrives() -> None:
        with pool.changed:
            while len(queue) > 2:
                pool.changed.wait()
        side.set_result("the side-by-side")

    thread = threading.Thread(target=side_arrives)
    thread.start()
    got = rep._share_the_figures(queue, side, [], tmp_path, reserve=2)
    thread.join()
    assert order == ["k3", "k2", "side", "k1", "k0"]
    assert got["side"] == "the side-by-side" and got["study"] is None
    assert set(got["drawn"]) == {"k0", "k1", "k2", "k3", "side"}


def _pixels(fig) -> np.ndarray:
    import io

    import matplotlib.image as mpimg

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    buf.seek(0)
    return mpimg.imread(buf, format="png")


def test_reused_paper_figures_have_the_pixels_of_new_ones():
    """Each kind drawn twice on its reused figure, with other content in between."""
    short = _chatter(3001)
    t = short.t
    u = np.sin(t)
    u[-1] = 1e3  # an input spike: the input axis is clipped and says so
    spike = Result(t, {"u": u, "y": -t, "e": 0.01 * t, "psi": 2.0 + 0 * t})
    plain = Result(t, {"u": 5 * np.cos(t), "y": t, "e": 3 * np.sin(t)})  # autoscaled, no psi
    metrics = {
        n: {"u_sum_t": 1.0 + i, "e_sum_t": 10.0**-i, "sigma2_u_s": 0.0, "e_sum_s": i}
        for i, n in enumerate(("a", "b", "c"))
    }
    kinds = {"a": "feedback", "b": "combined", "c": "feedforward"}
    calls = [
        (plots.group_figure, ({"a": short, "b": spike}, "two runs")),
        (plots.group_figure, ({"only": spike},)),  # clipped input axis, no title
        (plots.performance_scatter, (metrics, kinds, "stationary", ["c"])),
        (plots.performance_scatter, ({"a": metrics["a"]}, kinds, "transient")),
        (plots.group_figure, ({"plain": plain},)),
    ]
    for fn, args in calls:
        want = fn(*args)
        fresh = _pixels(want)
        plots._plt().close(want)
        got = _pixels(fn(*args, reuse=True))
        assert got.shape == fresh.shape
        assert np.array_equal(got, fresh), f"{fn.__name__}{args[1:]}: pixels differ"
    assert fn(*args, reuse=True) is fn(*args, reuse=True)  # really the same figure


def test_draw_job_reuses_and_a_failed_job_is_not_reused(tmp_path, monkeypatch):
    from servofunnel.experiments import runs

    job = plots.figure_jobs({"x": _chatter(2001)})[0]
    plots.draw_job(job, tmp_path)
    fig = plots.group_figure(*job[2], reuse=True)
    assert fig in runs._figures.values()

    def broken(*args, **kw):
        plots.group_figure(*args, **kw)
        raise ValueError("half drawn")

    monkeypatch.setattr(plots, "_REUSABLE", (broken,))
    with pytest.raises(ValueError, match="half drawn"):
        plots.draw_job(("bad", broken, job[2]), tmp_path)
    assert fig not in runs._figures.values()
    assert not (tmp_path / "bad.png").exists()


def _die() -> None:
    os._exit(3)  # a worker that dies (as on a crash in compiled code)


def test_job_queue_after_a_worker_died_names_the_job(tmp_path, capfd):
    from concurrent.futures.process import BrokenProcessPool

    pool = RunPool(2)
    queue = JobQueue(pool)
    try:
        with pytest.raises(BrokenProcessPool):
            pool.submit_call(_die).result()
        queue.put("a figure", _where, "x")
        _until_taken(pool, queue)  # the feeder has tried to hand it to a worker
        with pytest.raises(RuntimeError, match="a figure failed: BrokenProcessPool"):
            queue.collect()
    finally:
        queue.close()
        pool.shutdown()
    assert "Exception in thread" not in capfd.readouterr().err
