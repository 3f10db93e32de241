"""Studies under faults: damaged parts, killed clients, bad options, locks, compaction.

Waits are event-driven (a file appears, a process ends) with generous deadlines; no
assertion depends on how fast this machine is.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from servofunnel.cli.studies import main as study_main
from servofunnel.errors import UserError
from servofunnel.experiments.build import load_experiment, simulate_experiment
from servofunnel.studies import StudyStore, expand, load_study, run_configs, run_study
from servofunnel.studies.backends import check_scheduler_address
from servofunnel.studies.execute import METRICS
from servofunnel.studies.store import FANOUT

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def tiny_study(repeats: int = 1, **extra) -> dict:
    doc = {
        "name": "tiny",
        "base": "fb_P1_2kHz",
        "set": {"duration": 1.0},
        "repeats": repeats,
        "grid": [{"path": "rate", "values": [1000.0, 2000.0]}],
    }
    doc.update(extra)
    return doc


def wait_for(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


# ------------------------------------------------------------------ damaged parts
def test_truncated_part_is_named_by_report_and_recomputed_on_resume(tmp_path, capsys):
    out = tmp_path / "o"
    run_study(tiny_study(repeats=2), out, workers=1, progress=None, batch_size=1)
    import pyarrow.parquet as pq

    victim = StudyStore(out).part_files()[0]
    lost = pq.read_metadata(victim).num_rows
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])

    capsys.readouterr()
    assert study_main(["study-report", str(out)]) == 0
    o = capsys.readouterr()
    assert victim.name in o.out and "damaged" in o.out
    assert f"runs: {4 - lost} of 4 done ({lost} missing)" in o.out
    assert "Traceback" not in o.err

    assert study_main(["study", str(_write_doc(tmp_path, tiny_study(repeats=2))), "--out",
                       str(out), "--quiet", "--workers", "1", "--batch-size", "1"]) == 0
    o = capsys.readouterr()
    warn = [ln for ln in o.err.splitlines() if "damaged" in ln]
    assert len(warn) == 1 and victim.name in warn[0], o.err
    assert f"{lost} computed" in o.out
    assert (out / "damaged" / victim.name).is_file()  # kept for inspection, out of the way
    assert len(StudyStore(out).read()) == 4
    assert StudyStore(out).damaged == []


def test_flipped_bytes_in_a_metric_column_are_caught_by_the_page_checksum(tmp_path):
    out = tmp_path / "o"
    run_study(tiny_study(), out, workers=1, progress=None)
    (f,) = StudyStore(out).part_files()
    import pyarrow.parquet as pq

    meta = pq.ParquetFile(f).metadata
    col = meta.schema.names.index("e_sum_t")
    chunk = meta.row_group(0).column(col)
    start = chunk.data_page_offset
    raw = bytearray(f.read_bytes())
    for k in range(start + chunk.total_compressed_size - 8, start + chunk.total_compressed_size):
        raw[k] ^= 0xFF
    f.write_bytes(bytes(raw))
    store = StudyStore(out)
    assert len(store.read()) == 0
    assert [p.name for p, _ in store.damaged] == [f.name]


def _write_doc(tmp_path: Path, doc: dict) -> Path:
    from servofunnel.config.schema import dump_toml

    p = tmp_path / "study.toml"
    p.write_text(dump_toml(doc))
    return p


# ------------------------------------------------------------------ options
@pytest.mark.parametrize("address", ["foo:bar", "tcp://foo:bar", "nonsense", "tcp://h:0",
                                     "tcp://h:99999", "http://h:8786"])
def test_bad_scheduler_address_one_line_exit_2(address, tmp_path, capsys):
    f = _write_doc(tmp_path, tiny_study())
    code = study_main(["study", str(f), "--out", str(tmp_path / "o"), "--scheduler", address])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert "--scheduler" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "o").exists()  # refused before any work


def test_good_scheduler_addresses_are_normalised():
    assert check_scheduler_address("127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert check_scheduler_address("tls://node-3.cluster:8786") == "tls://node-3.cluster:8786"
    assert check_scheduler_address("tcp://[::1]:8786") == "tcp://[::1]:8786"


@pytest.mark.parametrize("argv, field", [(["--batch-size", "-1"], "--batch-size"),
                                         (["--workers", "0"], "--workers")])
def test_negative_options_refused_naming_the_option(argv, field, tmp_path, capsys):
    f = _write_doc(tmp_path, tiny_study())
    code = study_main(["study", str(f), "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"servofunnel: error: {field}")


def test_api_refuses_negative_batch_size(tmp_path):
    with pytest.raises(UserError, match=r"batch_size: must be an integer >= 0"):
        run_study(tiny_study(), tmp_path / "o", batch_size=-1, progress=None)


@pytest.mark.parametrize("key", ["grid", "random"])
def test_empty_axis_list_refused(key, tmp_path):
    from servofunnel.config.schema import ConfigError

    doc = tiny_study()
    doc[key] = []
    with pytest.raises(ConfigError, match=rf"^{key}: must not be empty"):
        load_study(doc)


def test_second_writer_of_a_study_directory_is_refused(tmp_path):
    out = tmp_path / "o"
    with StudyStore(out).lock():
        with pytest.raises(UserError, match=rf"another process \(pid {os.getpid()}\)"):
            run_study(tiny_study(), out, workers=1, progress=None)
    run_study(tiny_study(), out, workers=1, progress=None)  # free again


# ------------------------------------------------------------------ killed client
def _children(pid: int) -> set[int]:
    kids: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids |= {int(x) for x in (task / "children").read_text().split()}
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_killed_client_takes_its_pool_workers_with_it(tmp_path):
    doc = tiny_study(repeats=20, batch_size=1)
    doc["set"] = {"duration": 3.0}
    f = _write_doc(tmp_path, doc)
    out = tmp_path / "o"
    proc = subprocess.Popen([PY, "-m", "servofunnel.cli.studies", "study", str(f), "--out",
                             str(out), "--workers", "2", "--quiet"], cwd=ROOT,
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: proc.poll() is not None or (
            (out / "parts").is_dir() and any((out / "parts").glob("*.parquet"))), 120,
            "the first part")
        assert proc.poll() is None, "the study ended before it could be killed"
        workers = _children(proc.pid)
        assert len(workers) == 2, workers
        os.kill(proc.pid, signal.SIGKILL)  # the client only, not its process group
        proc.wait(timeout=30)
        wait_for(lambda: not any(_alive(w) for w in workers), 60, "the workers to end")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        for w in _children_safe(proc.pid):
            os.kill(w, signal.SIGKILL)


def _children_safe(pid: int) -> set[int]:
    try:
        return _children(pid)
    except FileNotFoundError:
        return set()


# ------------------------------------------------------------------ compaction
def test_compaction_bounds_the_file_count_and_keeps_every_row(tmp_path):
    """Synthetic rows through the store: 300 parts -> a few files; a crash between a
    merge and its clean-up (source files left) gives no duplicate rows."""
    from servofunnel.studies.plan import plan_configs

    cfg = load_experiment("fb_P1_2kHz").config
    n = 300
    plan = plan_configs([cfg] * n, ids=[f"r{i:04d}" for i in range(n)],
                        values=[{"k": i} for i in range(n)])
    store = StudyStore(tmp_path / "o")
    store.start(plan)
    for i in range(n):
        store.write_part([{"run_id": f"r{i:04d}", "k": i, "status": "ok",
                           **{m: float(i) for m in METRICS}}])
        assert len(store.part_files()) <= 3 * FANOUT
    files = store.part_files()
    assert len(files) < FANOUT and any(f.name.startswith("merged-L1") for f in files)
    # a merge that crashed before removing its sources: copy a merged file's sources back
    import shutil

    merged = next(f for f in files if f.name.startswith("merged-"))
    shutil.copy(merged, merged.with_name("part-00000000000000000001-0123456789ab.parquet"))
    reader = StudyStore(tmp_path / "o")
    df = reader.read()
    assert list(df["run_id"]) == [f"r{i:04d}" for i in range(n)]
    assert list(df["k"]) == list(range(n)) and list(df["e_sum_t"]) == [float(i) for i in range(n)]
    assert reader.done_ids() == {f"r{i:04d}" for i in range(n)}
    store.compact()
    assert len(store.part_files()) == 1
    assert list(StudyStore(tmp_path / "o").read()["run_id"]) == list(df["run_id"])


# ------------------------------------------------------------------ run_configs
def test_run_configs_rows_equal_single_runs_and_resume(tmp_path):
    sets = [["duration=1.0", f"seed={s}", "transient=[0.0, 0.5]", "stationary=[0.5, 1.0]"]
            for s in (0, 1)]
    cfgs = [load_experiment("fb_P1_2kHz", ov).config for ov in sets]
    bad = dict(cfgs[0], rate=-1.0)
    out = tmp_path / "o"
    s = run_configs([*cfgs, bad], out, values=[{"cand": 0}, {"cand": 1}, {"cand": 2}],
                    workers=1, progress=None)
    assert (s.total, s.computed, s.failed) == (3, 3, 1)
    df = StudyStore(out).read()
    assert list(df["cand"]) == [0, 1, 2]
    assert df["status"].iloc[2] == "invalid" and "rate" in df["error"].iloc[2]
    for i in range(len(cfgs)):
        ref = simulate_experiment(load_experiment("fb_P1_2kHz", sets[i])).metrics()
        for m in METRICS:
            assert df[m].iloc[i] == ref[m] or (math.isnan(ref[m]) and math.isnan(df[m].iloc[i]))
    again = run_configs([*cfgs, bad], out, workers=1, progress=None)
    assert again.computed == 0 and again.skipped == 3
    with pytest.raises(UserError, match="appears twice"):
        run_configs([cfgs[0], cfgs[0]], tmp_path / "d", progress=None)
    with pytest.raises(UserError, match="values: expected one entry per config"):
        run_configs(cfgs, tmp_path / "d", values=[{}], progress=None)


def test_plan_of_random_draws_matches_per_run_overrides():
    """The fast planner's documents and ids equal those built run by run."""
    from servofunnel.config.schema import apply_overrides
    from servofunnel.experiments.schema import EXPERIMENT
    from servofunnel.studies.plan import run_id
    from servofunnel.studies.schema import overrides_for, unset_paths

    doc = tiny_study(repeats=2, samples=3, random=[
        {"path": "bench.Fc", "distribution": "uniform", "low": 1.5, "high": 2.5},
        {"path": "controller.feedback.funnel.c", "distribution": "lognormal", "median": 0.4,
         "sigma": 0.1}])
    doc["grid"].append({"name": "ctl", "cases": [
        {"label": "a", "set": {"controller.feedback.funnel.q": 0.2}},
        {"label": "b", "unset": ["reference"]}]})
    study = load_study(doc)
    plan = expand(study)
    assert len(plan) == 2 * 2 * 3 * 2
    base_doc = apply_overrides(study.base, overrides_for(study.fixed), EXPERIMENT)
    for r in plan.runs:
        assign = {k: v for k, v in r.values.items() if k in (
            "rate", "bench.Fc", "controller.feedback.funnel.c", "seed")}
        if r.labels["ctl"] == "a":
            assign = {"rate": assign.pop("rate"), "controller.feedback.funnel.q": 0.2, **assign}
        unset = ["reference"] if r.labels["ctl"] == "b" else []
        ov = overrides_for(assign)
        assert r.doc == apply_overrides(unset_paths(base_doc, unset), ov, EXPERIMENT)
        assert r.run_id == run_id(study.base, unset, overrides_for(study.fixed) + ov)
        assert load_experiment(r.doc).config["seed"] == r.values["seed"]


def test_run_ids_are_those_of_earlier_versions():
    """Resume relies on run ids: these were computed by the run-by-run planner of commit
    a01a434 (before planning was made fast) and must never change."""
    ids = expand(load_study("sampling_rates")).ids
    assert ids[:3] == ["eb4821ee8e7194e9", "5e706cbc0025636e", "fe459bb1825bf0a4"]
    assert ids[-1] == "d498e3ce12f70113"


@pytest.mark.parametrize("v", [0.1, 1e-300, -2.5, 1e22, 123456789.0, 3, -7, 0, 2**40, 0.0,
                               -0.0, 5e-324, 1.7976931348623157e308])
def test_fast_literal_equals_the_toml_writer(v):
    from servofunnel.studies.plan import _literal_fast
    from servofunnel.studies.schema import overrides_for

    assert _literal_fast(v) == overrides_for({"x": v})[0][2:]


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=300, deadline=None)
@given(v=st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.integers(-2**62, 2**62)))
def test_fast_literal_equals_the_toml_writer_property(v):
    from servofunnel.studies.plan import _literal_fast
    from servofunnel.studies.schema import overrides_for

    assert _literal_fast(v) == overrides_for({"x": v})[0][2:]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_killed_pool_worker_is_one_line_exit_1_and_resumable(tmp_path):
    doc = tiny_study(repeats=20, batch_size=1)
    doc["set"] = {"duration": 3.0}
    f = _write_doc(tmp_path, doc)
    out = tmp_path / "o"
    cmd = [PY, "-m", "servofunnel.cli.studies", "study", str(f), "--out", str(out),
           "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: proc.poll() is not None or (
            (out / "parts").is_dir() and any((out / "parts").glob("*.parquet"))), 120,
            "the first part")
        assert proc.poll() is None, "the study ended before a worker could be killed"
        os.kill(min(_children(proc.pid)), signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    lines = err.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1, err
    assert "a worker process died" in lines[0] and "run again to resume" in lines[0]
    done = StudyStore(out).done_ids()
    s = run_study(f, out, workers=1, progress=None)
    assert s.skipped == len(done) and s.skipped + s.computed == 40


@pytest.mark.parametrize("content", [b"", b"{\"format\": ", b"\xff\xfe\x00", b"[1, 2]"])
def test_corrupt_manifest_is_one_line_exit_2(content, tmp_path, capsys):
    out = tmp_path / "o"
    run_study(tiny_study(), out, workers=1, progress=None)
    (out / "study.json").write_bytes(content)
    capsys.readouterr()
    assert study_main(["study-report", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "study.json" in err[0], err
    # running the study again rewrites the manifest and keeps the results
    assert run_study(tiny_study(), out, workers=1, progress=None).computed == 0
