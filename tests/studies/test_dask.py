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
