"""The calibration on the studies engine: batches, a killed subprocess, Dask, the CLI."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from servofunnel.cli.main import main as cli_main
from servofunnel.paper import calibration as cal
from servofunnel.paper.calibration import (
    BATCH_BENCH_SEEDS,
    Evaluation,
    _batches,
    _structure,
    evaluate_bench,
    run_calibration,
)
from servofunnel.paper.calibration_space import load_calibration, shipped_calibration_path
from servofunnel.sim.files import jsonable

TINY = shipped_calibration_path("calibration_tiny")


def _stored(out: Path) -> list[tuple[str, int]]:
    """Every (bench id, seed) in the evaluation store, once per time it was written."""
    items = []
    for p in sorted((out / "evaluations").glob("batch-*.json")):
        items += [(it["id"], int(it["seed"])) for it in json.loads(p.read_text())]
    return items


def _study(tmp_path: Path, **budget: int) -> Path:
    """calibration_tiny with another budget (same space: one compiled structure)."""
    text = TINY.read_text()
    for k, v in budget.items():
        text, n = re.subn(rf"(?m)^{k} = \d+$", f"{k} = {v}", text)
        assert n == 1, k
    p = tmp_path / "study.toml"
    p.write_text(text)
    return p


def test_batches_hold_whole_benches_grouped_by_structure():
    benches = []
    for i in range(12):
        values = {"delay": i % 3, "filter": ("first_order", "butter2")[i % 2], "Fc": 1.0 + i}
        benches.append(Evaluation(f"b{i:02d}", "screen", {}, values))
    missing = [(ev, s) for ev in benches for s in range(5)]
    batches = _batches(missing, slots=2)
    flat = [(bid, seed) for b in batches for bid, _, seed in b]
    assert sorted(flat) == sorted((ev.id, s) for ev, s in missing)  # each once
    by_id = {ev.id: ev for ev in benches}
    for b in batches:
        assert len(b) <= BATCH_BENCH_SEEDS
        ids = [bid for bid, _, _ in b]
        for bid in set(ids):  # a bench's seeds are together and complete in one batch
            assert ids.count(bid) == 5
    # the order of benches follows their structure: each structure is one contiguous run
    keys = [repr(_structure(by_id[bid].values)) for b in batches for bid, _, s in b if s == 0]
    runs = [k for i, k in enumerate(keys) if i == 0 or keys[i - 1] != k]
    assert len(runs) == len(set(keys)) == 6
    # few benches on many slots: one bench per batch, so every slot gets work
    assert len(_batches(missing[:10], slots=4)) == 2


def test_seeds_of_a_bound_bench_equal_a_fresh_binding():
    """A bench's second seed is run without rebinding: it must equal the same seed run
    right after another bench was bound (a stale binding would give the other bench)."""
    st = load_calibration(TINY)
    a, b = (st.space.bench_values(st.space.point([x] * len(st.space.axes))) for x in (0.2, 0.8))
    evaluate_bench(a, 0)
    direct = evaluate_bench(a, 1)  # a still bound
    evaluate_bench(b, 0)
    fresh = evaluate_bench(a, 1)  # bound again
    same = json.dumps(direct["metrics"], sort_keys=True)  # exact (NaN = NaN)
    assert direct["error"] is None and same == json.dumps(fresh["metrics"], sort_keys=True)
    assert direct["holds"] == fresh["holds"] and direct["t_exit"] == fresh["t_exit"]
    other = evaluate_bench(b, 1)
    assert json.dumps(other["metrics"], sort_keys=True) != same


def test_killed_subprocess_resumes_without_recomputing(tmp_path):
    st = load_calibration(TINY)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "servofunnel.paper.calibration", str(TINY), str(out), "--jobs", "1"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    try:
        deadline = time.monotonic() + 300  # a failsafe only: the kill follows the first file
        while not list((out / "evaluations").glob("batch-*.json")) if out.exists() else True:
            assert proc.poll() is None, "the study ended before it wrote a batch"
            assert time.monotonic() < deadline
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    before = _stored(out)
    total = st.screen * st.screen_seeds + st.confirm * (st.seeds - st.screen_seeds)
    total += st.cma_generations * st.cma_popsize * st.seeds
    assert 1 <= len(before) < total  # killed mid-study
    res = run_calibration(st, out, jobs=1, stream=open(os.devnull, "w"))
    after = _stored(out)
    assert res.computed == total - len(before) == len(after) - len(before)
    assert len(set(after)) == len(after) == total  # no bench-seed computed twice


def test_tiny_study_through_the_cli_on_a_dask_cluster(tmp_path, capsys):
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    study = _study(tmp_path, screen=2, confirm=0, seeds=1, screen_seeds=1)
    out = tmp_path / "out"
    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,  # the worker is a thread of this process, on a real tcp scheduler
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=50,
    ) as cluster:
        rc = cli_main(["calibrate", str(study), str(out), "--scheduler", cluster.scheduler_address])
        (worker,) = cluster.workers.values()
        executed = worker.state.executed_count  # the batches ran on the cluster's worker
    assert rc == 0, capsys.readouterr().err
    assert "2 benches, 2 bench-seeds computed" in capsys.readouterr().out
    items = [it for p in (out / "evaluations").glob("batch-*.json")
             for it in json.loads(p.read_text())]
    assert len(items) == 2 and executed == 2  # two benches, one batch each
    for it in items:  # what the cluster computed = the bench evaluated in this process
        want = evaluate_bench(it["values"], it["seed"])
        got = it["record"]
        assert got["holds"] == want["holds"] and got["t_exit"] == want["t_exit"]
        # exact: the stored JSON keeps every digit (and NaN as null)
        assert got["metrics"] == jsonable(want["metrics"])
    assert (out / "calibration.md").is_file()


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--jobs", "0"], "jobs: must be an integer >= 1"),
        (["--jobs", "2", "--scheduler", "tcp://127.0.0.1:1"], "not allowed with"),
        (["--scheduler", "nonsense"], "scheduler: expected tcp://HOST:PORT"),
    ],
)
def test_cli_errors_are_one_line_exit_2(tmp_path, capsys, args, match):
    try:
        rc = cli_main(["calibrate", "calibration_tiny", str(tmp_path / "o"), *args])
    except SystemExit as exc:  # argparse's errors exit from the parser
        rc = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and match in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "o").exists()  # nothing written


def test_unknown_study_is_one_line_exit_2(tmp_path, capsys):
    assert cal.main(["nope", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no shipped study 'nope'" in err[0]
