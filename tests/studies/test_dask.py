"""A study on a real Dask cluster (scheduler + 2 workers on 127.0.0.1) equals the local run."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from servofunnel.studies import StudyStore, run_study
from servofunnel.studies.execute import METRICS

BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_workers(address: str, n: int, timeout: float = 60.0) -> None:
    from distributed import Client

    deadline = time.monotonic() + timeout
    while True:
        try:
            with Client(address, timeout="2s") as c:
                c.wait_for_workers(n, timeout=max(1.0, deadline - time.monotonic()))
                return
        except (OSError, TimeoutError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    log = tmp_path_factory.mktemp("dask")
    dask = str(BIN / "dask")
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=open(log / "s.log", "w"),
            stderr=subprocess.STDOUT,
        )
    ]
    try:
        for i in range(2):
            procs.append(
                subprocess.Popen(
                    [
                        dask,
                        "worker",
                        address,
                        "--nworkers",
                        "1",
                        "--nthreads",
                        "1",
                        "--no-dashboard",
                        "--local-directory",
                        str(log / f"w{i}"),
                    ],
                    stdout=open(log / f"w{i}.log", "w"),
                    stderr=subprocess.STDOUT,
                )
            )
        _wait_workers(address, 2)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=3)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


STUDY = {
    "name": "dask_small",
    "base": "combined_P6_2kHz",
    "set": {"duration": 2.0},
    "repeats": 2,
    "batch_size": 2,
    "grid": [
        {"path": "rate", "values": [1000.0, 2000.0]},
        {
            "name": "controller",
            "cases": [
                {"label": "feedback", "unset": ["controller.feedforward"]},
                {"label": "combined", "set": {"controller.feedforward.f_act": 0.08}},
            ],
        },
    ],
    "samples": 2,
    "random": [{"path": "bench.Fc", "distribution": "uniform", "low": 1.5, "high": 2.5}],
}


def test_dask_cluster_gives_exactly_the_local_results(cluster, tmp_path):
    local = tmp_path / "local"
    remote = tmp_path / "remote"
    s_local = run_study(STUDY, local, workers=2, progress=None)
    s_remote = run_study(STUDY, remote, scheduler=cluster, progress=None)
    assert s_local.total == s_remote.total == 16
    assert s_remote.computed == 16 and s_remote.failed == 0
    a = StudyStore(local).read().set_index("run_id").sort_index()
    b = StudyStore(remote).read().set_index("run_id").sort_index()
    assert list(a.index) == list(b.index)
    assert (a["status"] == b["status"]).all()
    for m in (*METRICS, "t_left_funnel", "bench.Fc", "rate"):
        for x, y in zip(a[m], b[m], strict=True):
            assert (math.isnan(x) and math.isnan(y)) or x == y, m
    # the work really ran on the cluster's two worker processes, not in this process
    workers = set(b["worker"])
    assert len(workers) == 2
    assert not any(w.endswith(f":{__import__('os').getpid()}") for w in workers)
    # resume through the cluster: nothing left to compute
    again = run_study(STUDY, remote, scheduler=cluster, progress=None)
    assert again.computed == 0 and again.skipped == 16


def test_unreachable_scheduler_is_a_user_error(tmp_path, monkeypatch):
    from servofunnel.errors import UserError
    from servofunnel.studies import backends

    monkeypatch.setattr(backends, "DASK_CONNECT_TIMEOUT", "1s")

    with pytest.raises(UserError, match="cannot connect"):
        run_study(STUDY, tmp_path / "x", scheduler=f"tcp://127.0.0.1:{_free_port()}", progress=None)


# ------------------------------------------------------------------ faults on a cluster
def _traced_batch(payload):
    """A batch that records each execution (batch index, worker pid) and takes a moment."""
    import os as _os
    import time as _time
    import uuid as _uuid
    from pathlib import Path as _Path

    index, trace, pause = payload
    (_Path(trace) / f"{index}-{_os.getpid()}-{_uuid.uuid4().hex[:6]}").touch()
    _time.sleep(pause)
    return index


@pytest.fixture
def local_cluster():
    import cloudpickle
    from distributed import LocalCluster

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import tests
    cluster = LocalCluster(n_workers=3, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", silence_logs=50)
    try:
        yield cluster
    finally:
        cluster.close()
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def test_batches_are_sized_for_the_cluster_not_this_machine(local_cluster):
    from servofunnel.studies.backends import DaskBackend

    with DaskBackend(local_cluster.scheduler_address) as b:
        assert b.slots == 3  # three worker threads; this machine has os.cpu_count() cores
        assert b.window() == 8


def test_worker_killed_at_90_percent_recomputes_only_unfinished_batches(local_cluster, tmp_path):
    """Event-driven: the worker is killed from the callback of the 90 % batch."""
    import os
    import signal

    from distributed import Client

    from servofunnel.studies.execute import execute_batches

    n = 40
    trace = tmp_path / "trace"
    trace.mkdir()
    with Client(local_cluster.scheduler_address) as c:
        pids = sorted(c.run(os.getpid).values())
    delivered: list[int] = []
    at_kill: dict[str, object] = {}

    def on_result(i, result):
        assert result == i
        delivered.append(i)
        if len(delivered) == int(0.9 * n):
            at_kill["delivered"] = set(delivered)
            # the worker that ran most of the finished batches holds their results (if the
            # client kept its futures, they would all be computed again)
            runs = [p.name.split("-")[1] for p in trace.iterdir()]
            victim = max(pids, key=lambda p: runs.count(str(p)))
            at_kill["victim_runs"] = runs.count(str(victim))
            os.kill(victim, signal.SIGKILL)

    payloads = [(i, str(trace), 0.05) for i in range(n)]
    execute_batches(payloads, on_result, scheduler=local_cluster.scheduler_address,
                    fn=_traced_batch)
    assert sorted(delivered) == list(range(n))  # every batch delivered once
    runs = {}
    for p in trace.iterdir():
        i = int(p.name.split("-")[0])
        runs[i] = runs.get(i, 0) + 1
    finished = at_kill["delivered"]
    assert at_kill["victim_runs"] >= 5  # the killed worker had finished a fair share
    assert all(runs[i] == 1 for i in finished), {i: runs[i] for i in finished if runs[i] > 1}
    assert sum(runs.values()) - n <= n - len(finished)  # at most the unfinished ones again


def test_killed_scheduler_is_one_line_exit_1(tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = str(BIN / "dask")
    f = tmp_path / "s.toml"
    f.write_text('base = "fb_P1_2kHz"\nrepeats = 40\nbatch_size = 1\nset = { duration = 3.0 }\n'
                 '[[grid]]\npath = "rate"\nvalues = [1000.0]\n')
    out = tmp_path / "o"
    log = open(tmp_path / "dask.log", "w")
    sched = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"], stdout=log, stderr=subprocess.STDOUT)
    procs = [sched]
    try:
        procs.append(subprocess.Popen([dask, "worker", address, "--nworkers", "1",
                                       "--nthreads", "1", "--no-dashboard", "--local-directory",
                                       str(tmp_path / "w")], stdout=log,
                                      stderr=subprocess.STDOUT))
        _wait_workers(address, 1)
        client = subprocess.Popen([str(BIN / "servofunnel"), "study", str(f), "--out", str(out),
                                   "--scheduler", address, "--quiet"], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        procs.append(client)
        deadline = time.monotonic() + 120
        while client.poll() is None and not (
                (out / "parts").is_dir() and any((out / "parts").glob("*.parquet"))):
            assert time.monotonic() < deadline, "no part written"
            time.sleep(0.05)
        assert client.poll() is None, client.communicate()
        sched.kill()
        _, err = client.communicate(timeout=120)
        lines = err.strip().splitlines()
        assert client.returncode == 1, err
        assert len(lines) == 1 and "lost the scheduler" in lines[0], err
        assert "finished batches are kept" in lines[0]
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.kill()
            p.wait()
        log.close()
    # the finished batches are there; nothing is half-written
    from servofunnel.studies import StudyStore

    store = StudyStore(out)
    assert 1 <= len(store.done_ids()) < 40 and store.damaged == []
