"""Tests of servofunnel.sim.results (Result, Event, run directories) and servofunnel.sim.files."""

from __future__ import annotations

import json
import math
import os
import stat
import tempfile
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from servofunnel.sim import files as sfio
from servofunnel.sim import results as results_mod
from servofunnel.sim.metrics import paper_metrics
from servofunnel.sim.results import Event, Result, ResultError

matplotlib.use("Agg")


def bits(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a.view(np.uint8)


def make_result(n: int = 301, status: str = "ok", events=()) -> Result:
    t = np.arange(n) * 0.05
    return Result(
        t,
        {
            "u": np.sin(t),
            "u_ffw": 0.5 * np.sin(t),
            "u_fb": 0.5 * np.sin(t),
            "y": np.cos(t),
            "y_ref": np.cos(t) + 0.01,
            "e": -0.01 + 0.001 * np.sin(7 * t),
            "psi": 5 * np.exp(-0.3 * t) + 0.3,
            "q": np.column_stack([t, -t]),
            "stick": (np.arange(n) % 3 == 0),
            "k_newton": np.arange(n, dtype=np.int64),
        },
        status=status,
        events=events,
        meta={"config": {"rate": 20.0, "funnel": {"c": 0.3}}, "bench": "test"},
    )


# -- Event --------------------------------------------------------------------------------


def test_event_coerces_values_and_round_trips_through_json_with_nan():
    ev = Event(1.5, "left_funnel", "left", {"e": np.float64(0.31), "x": np.array([1, np.inf]),
                                               "n": np.int64(3), "who": "sensor"})
    assert ev.values == {"e": 0.31, "x": (1.0, math.inf), "n": 3, "who": "sensor"}
    d = json.loads(json.dumps(ev.to_dict(), allow_nan=False))
    back = Event.from_dict(d)
    assert back.t == 1.5 and back.kind == "left_funnel" and back.message == "left"
    assert back.values["x"][0] == 1.0 and math.isnan(back.values["x"][1])  # inf -> null -> NaN
    assert back.values["n"] == 3 and back.values["who"] == "sensor"
    hash(ev)  # frozen and hashable although values is a dict


@pytest.mark.parametrize("kind", ["", "ok", 3])
def test_event_kind_must_be_a_non_empty_string_other_than_ok(kind):
    with pytest.raises(ResultError, match=r"Event\.kind: must be a non-empty string"):
        Event(0.0, kind)


def test_event_values_must_be_numbers_strings_or_number_sequences():
    with pytest.raises(ResultError, match=r"Event.values\['x'\]"):
        Event(0.0, "watchdog", "", {"x": {"a": 1}})


# -- construction and access --------------------------------------------------------------


def test_access_by_attribute_item_and_names():
    res = make_result()
    assert res.names[:3] == ("u", "u_ffw", "u_fb")
    assert res.y is res["y"]
    assert res["t"] is res.t
    assert len(res) == 301 and "q" in res and "nope" not in res
    assert res.q.shape == (301, 2)
    with pytest.raises(AttributeError, match="no attribute or signal 'nope'"):
        _ = res.nope
    with pytest.raises(KeyError, match="no signal 'nope'"):
        res["nope"]
    r = Result(np.arange(3.0), {"plant.q": np.zeros((3, 2))})
    assert r["plant.q"].shape == (3, 2)
    assert "Result(status='ok', N=3" in repr(r)


def test_signals_are_copied_and_read_only():
    u = np.zeros(4)
    res = Result(np.arange(4.0), {"u": u})
    u[0] = 1.0
    assert res.u[0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        res.u[0] = 2.0


@pytest.mark.parametrize(
    ("t", "signals", "status", "match"),
    [
        (np.arange(3.0), {"u": np.zeros(4)}, "ok", r"signals\['u'\]: must have shape \(3,\)"),
        (np.arange(3.0), {"u": np.zeros((3, 0))}, "ok", r"with k >= 1, got \(3, 0\)"),
        (np.arange(3.0), {"u": np.array(["a", "b", "c"])}, "ok", "must be numeric or boolean"),
        (np.arange(3.0), {"t": np.zeros(3)}, "ok", "clashes with a Result attribute"),
        (np.arange(3.0), {"plot": np.zeros(3)}, "ok", "clashes with a Result attribute"),
        (np.arange(3.0), {"q[0]": np.zeros(3)}, "ok", "without '\\[', '\\]'"),
        (np.array([0.0, 2.0, 1.0]), {}, "ok", "t: must be strictly increasing"),
        (np.array([0.0, np.inf]), {}, "ok", "t: must be finite"),
        (np.arange(3.0), {}, "diverged", "status: must be 'ok' or the kind of one of the events"),
    ],
)
def test_inconsistent_results_are_rejected(t, signals, status, match):
    with pytest.raises(ResultError, match=match):
        Result(t, signals, status=status)


def test_metrics_use_u_and_e_and_the_windows_from_meta():
    res = make_result()
    assert res.metrics() == paper_metrics(res.t, res.u, res.e)
    res.meta["transient"] = (0.0, 5.0)
    res.meta["stationary"] = [5.0, 15.0]
    assert res.metrics() == paper_metrics(res.t, res.u, res.e, (0.0, 5.0), (5.0, 15.0))
    with pytest.raises(KeyError, match="metrics need signal 'e'"):
        Result(np.arange(3.0), {"u": np.zeros(3)}).metrics()


def test_to_pandas_expands_vector_signals():
    df = make_result(5).to_pandas()
    assert list(df.columns) == [
        "t", "u", "u_ffw", "u_fb", "y", "y_ref", "e", "psi", "q[0]", "q[1]", "stick", "k_newton"
    ]
    assert df["q[1]"].to_numpy().tolist() == [-0.0, -0.05, -0.1, -0.15000000000000002, -0.2]
    assert df["stick"].dtype == bool and df["k_newton"].dtype == np.int64


def test_truncate_keeps_status_and_events():
    ev = Event(14.0, "left_funnel", "out", {"e": 1.0})
    res = make_result(status="left_funnel", events=[ev])
    short = res.truncate(100)
    assert len(short) == 100 and short.q.shape == (100, 2)
    assert np.array_equal(short.t, res.t[:100])
    assert short.status == "left_funnel" and short.events == (ev,)
    assert len(res.truncate(0)) == 0
    for k in (-1, 302, 1.5, True):
        with pytest.raises(ResultError, match=r"k: must be an integer in \[0, 301\]"):
            res.truncate(k)


# -- run directories ----------------------------------------------------------------------


def test_save_and_load_round_trip_bitwise(tmp_path):
    special = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324, 1.7976931348623157e308,
                        0.1, 1 / 3])
    n = special.size
    ev = Event(0.35, "nonfinite", "state became inf", {"x": [1.0, np.nan], "psi": np.inf})
    res = Result(
        np.arange(n) * 0.05,
        {"u": special, "e": special[::-1].copy(), "q": np.column_stack([special, -special]),
         "w": special.reshape(n, 1), "flag": np.ones(n, bool), "k": np.arange(n)},
        status="nonfinite",
        events=[ev],
        meta={"config": {"a": {"b": [1, 2]}}, "window": (1, 2), "note": None},
    )
    d = res.save(tmp_path / "run")
    assert sorted(os.listdir(d)) == ["_COMPLETE", "run.json", "timeseries.parquet"]
    back = Result.load(d)
    assert back.names == res.names and back.status == "nonfinite"
    assert np.array_equal(bits(back.t), bits(res.t))
    for name in res.names:
        assert back[name].dtype == res[name].dtype, name
        assert back[name].shape == res[name].shape, name
        assert np.array_equal(bits(back[name]), bits(res[name])), name
    (bev,) = back.events
    assert bev.kind == "nonfinite" and bev.t == 0.35
    assert bev.values["x"][0] == 1.0 and math.isnan(bev.values["x"][1])
    assert math.isnan(bev.values["psi"])
    assert back.meta["config"] == {"a": {"b": [1, 2]}}
    assert back.meta["window"] == [1, 2] and back.meta["note"] is None
    assert set(back.meta["versions"]) >= {"python", "numpy", "casadi", "servofunnel"}


def test_run_json_is_strict_json_with_nan_as_null(tmp_path):
    t = np.arange(3.0)  # too short for the stationary window: NaN metrics
    res = Result(t, {"u": np.ones(3), "e": np.zeros(3)}, meta={"versions": {"x": "1"}})
    res.save(tmp_path)

    def no_constants(name):
        raise AssertionError(f"illegal JSON token {name}")

    run = json.loads((tmp_path / "run.json").read_text(), parse_constant=no_constants)
    assert {"status", "events", "metrics", "config", "versions", "meta"} <= set(run)
    assert run["metrics"]["sigma2_u_s"] is None and run["metrics"]["u_sum_t"] == 2.0
    assert run["versions"] == {"x": "1"}
    m = Result.load_metrics(tmp_path)
    assert math.isnan(m["e_sum_s"]) and m["u_sum_t"] == 2.0
    assert math.isnan(Result.load(tmp_path).metrics()["e_sum_s"])


def test_empty_and_metricless_results_round_trip(tmp_path):
    empty = Result(np.zeros(0), {"u": np.zeros(0), "q": np.zeros((0, 2))},
                   status="newton_failed", events=[Event(0.0, "newton_failed", "no convergence")])
    back = Result.load(empty.save(tmp_path / "a"))
    assert len(back) == 0 and back.q.shape == (0, 2) and back.status == "newton_failed"
    plain = Result(np.arange(2.0), {"y": np.zeros(2)})
    run = json.loads((plain.save(tmp_path / "b") / "run.json").read_text())
    assert run["metrics"] == {} and run["config"] is None


def test_incomplete_or_modified_directories_are_refused(tmp_path):
    d = make_result().save(tmp_path / "run")
    assert sfio.is_complete(d)
    (d / "_COMPLETE").unlink()
    with pytest.raises(ResultError, match="not a complete run directory"):
        Result.load(d)
    assert len(Result.load(d, require_complete=False)) == 301
    sfio.mark_complete(d)
    with open(d / "timeseries.parquet", "ab") as fh:  # rewritten after marking
        fh.write(b"x")
    assert not sfio.is_complete(d)


def test_save_without_marking_for_files_that_follow(tmp_path):
    d = make_result().save(tmp_path / "run")
    make_result(10).save(d, complete=False)
    assert not sfio.is_complete(d)
    (d / "figure.png").write_bytes(b"png")
    sfio.mark_complete(d)
    assert len(Result.load(d)) == 10


def test_a_crash_while_saving_leaves_the_directory_incomplete(tmp_path, monkeypatch):
    d = make_result().save(tmp_path / "run")
    old_json = (d / "run.json").read_bytes()

    def boom(obj, path, **kw):
        raise OSError("disk full")

    monkeypatch.setattr(results_mod, "write_json_atomic", boom)
    with pytest.raises(OSError, match="disk full"):
        make_result(50).save(d)
    assert not sfio.is_complete(d)  # the marker was removed before rewriting
    assert (d / "run.json").read_bytes() == old_json  # the old file is untouched
    assert [p for p in os.listdir(d) if p.endswith(".tmp")] == []
    with pytest.raises(ResultError, match="not a complete run directory"):
        Result.load(d)


def test_to_csv_round_trips_through_pandas(tmp_path):
    res = make_result(40)
    res.to_csv(tmp_path / "r.csv")
    df = pd.read_csv(tmp_path / "r.csv")
    ref = res.to_pandas()
    assert list(df.columns) == list(ref.columns)
    for c in ref.columns:
        assert np.array_equal(df[c].to_numpy(), ref[c].to_numpy()), c


def test_to_mat_writes_signals_status_and_events(tmp_path):
    ev = Event(14.0, "left_funnel", "out of the funnel")
    res = make_result(status="left_funnel", events=[ev])
    res.to_mat(tmp_path / "r.mat")
    m = scipy.io.loadmat(tmp_path / "r.mat")
    assert m["t"].shape == (301, 1) and m["q"].shape == (301, 2)
    assert np.array_equal(m["u"][:, 0], res.u)
    assert str(m["status"][0]) == "left_funnel"
    assert float(m["events"]["t"][0, 0][0, 0]) == 14.0
    dotted = Result(np.arange(2.0), {"plant.q": np.ones((2, 2)), "plant_q": np.ones(2)})
    with pytest.raises(ResultError, match="maps to the MATLAB name 'plant_q'"):
        dotted.to_mat(tmp_path / "d.mat")
    Result(np.arange(2.0), {"plant.q": np.ones((2, 2))}).to_mat(tmp_path / "d.mat")
    assert scipy.io.loadmat(tmp_path / "d.mat")["plant_q"].shape == (2, 2)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(0, 40),
    widths=st.lists(st.sampled_from([None, 1, 3]), min_size=1, max_size=4),
    data=st.data(),
)
def test_save_load_round_trip_property(n, widths, data):
    signals = {}
    for i, w in enumerate(widths):
        shape = (n,) if w is None else (n, w)
        signals[f"s{i}"] = data.draw(hnp.arrays(np.float64, shape, elements=st.floats()))
    t = np.arange(n) * 1e-3
    res = Result(t, signals)
    with tempfile.TemporaryDirectory() as d:
        back = Result.load(res.save(d))
    for name, arr in signals.items():
        assert back[name].shape == arr.shape
        assert np.array_equal(bits(back[name]), bits(arr))


# -- plotting -----------------------------------------------------------------------------


def test_plot_default_panels_with_funnel_and_events():
    import matplotlib.pyplot as plt

    res = make_result(status="left_funnel", events=[Event(10.0, "left_funnel", "out")])
    fig = res.plot()
    axes = fig.get_axes()
    assert len(axes) == 3
    labels = [[ln.get_label() for ln in ax.get_lines()] for ax in axes]
    assert {"u", "u_ffw", "u_fb"} <= set(labels[0])
    assert {"y", "y_ref"} <= set(labels[1])
    assert "e" in labels[2]
    assert len(axes[2].collections) == 1  # the ±psi band
    assert "left_funnel at t = 10 s" in axes[0].get_title()
    plt.close(fig)


def test_plot_custom_panels_and_given_axes():
    import matplotlib.pyplot as plt

    res = make_result()
    fig, ax = plt.subplots(2, 1)
    out = res.plot(axes=ax, signals=[["q"], "e"])
    assert out is fig
    assert [ln.get_label() for ln in ax[0].get_lines()] == ["q[0]", "q[1]"]
    with pytest.raises(ValueError, match="axes: expected 2 axes, got 1"):
        res.plot(axes=[ax[0]], signals=[["u"], ["e"]])
    with pytest.raises(KeyError, match="no signal 'nope'"):
        res.plot(signals=[["nope"]])
    plt.close("all")


# -- io -----------------------------------------------------------------------------------


def test_atomic_writer_failure_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "data.bin"
    target.write_bytes(b"old content")
    with pytest.raises(RuntimeError, match="interrupted"), sfio.atomic_writer(target) as fh:
        fh.write(b"new, partial")
        fh.flush()
        raise RuntimeError("interrupted")
    assert target.read_bytes() == b"old content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.bin"]
    # no old file: nothing appears at all
    with pytest.raises(RuntimeError), sfio.atomic_writer(tmp_path / "new.txt", "w") as fh:
        fh.write("x")
        raise RuntimeError
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.bin"]


def test_atomic_writes_replace_content_and_keep_permissions(tmp_path):
    target = tmp_path / "f.txt"
    target.write_text("old")
    os.chmod(target, 0o640)
    sfio.atomic_write_text(target, "new\nline\r\n")
    assert target.read_bytes() == b"new\nline\r\n"
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
    sfio.atomic_write_bytes(tmp_path / "b", b"\x00\x01")
    assert (tmp_path / "b").read_bytes() == b"\x00\x01"
    with pytest.raises(ValueError, match="mode: must be one of 'wb', 'w'"), sfio.atomic_writer(
        target, "a"
    ):
        pass
    with pytest.raises(FileNotFoundError, match="does not exist"):
        sfio.atomic_write_text(tmp_path / "missing" / "f.txt", "x")


def test_write_json_atomic_writes_strict_json(tmp_path):
    p = tmp_path / "x.json"
    sfio.write_json_atomic(
        {"a": np.float64(np.nan), "b": [np.inf, 1.5], "c": np.arange(3), "d": np.bool_(True),
         "e": Path("x/y"), 1: None},
        p,
    )
    text = p.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [None, 1.5], "c": [0, 1, 2], "d": True,
                                "e": "x/y", "1": None}
    with pytest.raises(TypeError, match="cannot write a object to JSON"):
        sfio.write_json_atomic({"x": object()}, p)
    assert json.loads(p.read_text())["b"] == [None, 1.5]  # failed write left the old file


def test_write_parquet_atomic(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"x": np.array([1.0, np.nan])})
    sfio.write_parquet_atomic(table, tmp_path / "x.parquet")
    back = pq.read_table(tmp_path / "x.parquet").column("x").to_numpy()
    assert np.array_equal(bits(back), bits(np.array([1.0, np.nan])))


def test_completion_marker(tmp_path):
    assert not sfio.is_complete(tmp_path / "absent")
    (tmp_path / "a.txt").write_text("abc")
    assert not sfio.is_complete(tmp_path)
    marker = sfio.mark_complete(tmp_path)
    import hashlib

    digest = hashlib.sha256(b"abc").hexdigest()
    assert json.loads(marker.read_text()) == {"files": {"a.txt": {"size": 3, "sha256": digest}}}
    assert sfio.is_complete(tmp_path)
    (tmp_path / "a.txt").write_text("abcd")
    assert not sfio.is_complete(tmp_path)
    sfio.mark_complete(tmp_path)
    (tmp_path / "a.txt").unlink()
    assert not sfio.is_complete(tmp_path)
    marker.write_text("garbage")
    assert not sfio.is_complete(tmp_path)
    sfio.clear_complete(tmp_path)
    sfio.clear_complete(tmp_path)  # idempotent
    assert not marker.exists()
    with pytest.raises(NotADirectoryError):
        sfio.mark_complete(tmp_path / "absent")


def test_marker_hashes_catch_flipped_bytes_of_the_same_size(tmp_path):
    """Issue 10 item 6: 64 flipped bytes in the time series no longer read back complete."""
    d = make_result().save(tmp_path / "run")
    assert sfio.check_complete(d) is None
    f = d / "timeseries.parquet"
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])
    f.write_bytes(bytes(data))
    assert f.stat().st_size == len(data)  # same size: a size check cannot see it
    why = sfio.check_complete(d)
    assert why is not None and "timeseries.parquet" in why and "SHA-256" in why
    with pytest.raises(ResultError, match="content differs"):
        Result.load(d)


def test_marker_lists_only_the_files_named(tmp_path):
    d = make_result().save(tmp_path / "run")
    (d / "notes.txt").write_text("user's file")
    assert sorted(sfio.manifest_files(d)) == ["run.json", "timeseries.parquet"]
    sfio.mark_complete(d, ["run.json"])
    assert sfio.manifest_files(d) == ["run.json"]
    with pytest.raises(FileNotFoundError, match=r"figure\.png"):
        sfio.mark_complete(d, ["figure.png"])
    # a manifest of the old format (sizes only) is not accepted as complete
    (d / "_COMPLETE").write_text('{"files": {"run.json": 10}}')
    assert "not a manifest" in sfio.check_complete(d)


def test_stale_temporaries_of_dead_writers_are_removed(tmp_path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    pid = int(dead.stdout)
    stale = tmp_path / f".run.json.{pid}.abc123.tmp"
    live = tmp_path / f".run.json.{os.getpid()}.xyz789.tmp"  # a concurrent writer: kept
    foreign = tmp_path / ".something.tmp"  # not ours: kept
    for f in (stale, live, foreign):
        f.write_text("partial")
    sfio.atomic_write_text(tmp_path / "other.txt", "x")  # the next write cleans up
    assert not stale.exists() and live.exists() and foreign.exists()
    stale.write_text("partial")
    assert sfio.remove_stale_temporaries(tmp_path) == [stale.name]


def test_a_killed_atomic_write_leaves_no_temporary_after_the_next(tmp_path):
    """kill -9 inside atomic_writer: the temporary stays until the next write removes it."""
    import signal
    import subprocess
    import sys

    code = (
        "import os, signal, sys\n"
        "from servofunnel.sim.files import atomic_writer\n"
        "with atomic_writer(sys.argv[1], 'w') as fh:\n"
        "    fh.write('half'); fh.flush()\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    target = tmp_path / "run.json"
    p = subprocess.run([sys.executable, "-c", code, str(target)], capture_output=True)
    assert p.returncode == -signal.SIGKILL
    left = [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
    assert len(left) == 1 and not target.exists()
    sfio.atomic_write_text(target, "{}")
    assert sorted(os.listdir(tmp_path)) == ["run.json"]


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"garbage{", "not valid JSON"),
        (b'{"status": "ok", "events": [', "not valid JSON"),
        (b"", "empty"),
        (b"\x89PNG\r\n\x1a\n\x00\xff\xfe", "not UTF-8"),
        (b"[1, 2, 3]", "must hold a JSON object"),
        (b'"ok"', "must hold a JSON object"),
    ],
)
def test_corrupt_run_json_is_one_clear_error(tmp_path, content, needle):
    d = make_result().save(tmp_path / "run")
    (d / "run.json").write_bytes(content)
    with pytest.raises(ResultError, match=needle):
        Result.load(d, require_complete=False)
    with pytest.raises(ResultError, match=needle):
        Result.load_metrics(d)


def test_run_json_of_wrong_types_is_one_clear_error(tmp_path):
    d = make_result().save(tmp_path / "run")
    run = json.loads((d / "run.json").read_text())
    for key, bad in (("signals", [1, 2]), ("signals", {"u": 3}), ("events", [{"t": 1}]),
                     ("status", 5)):
        broken = dict(run, **{key: bad})
        (d / "run.json").write_text(json.dumps(broken))
        with pytest.raises(ResultError):
            Result.load(d, require_complete=False)
    for bad in ([1], {"u_sum_t": "x"}):
        (d / "run.json").write_text(json.dumps(dict(run, metrics=bad)))
        with pytest.raises(ResultError, match="metrics"):
            Result.load_metrics(d)
    (d / "run.json").unlink()
    (d / "run.json").mkdir()
    with pytest.raises(ResultError, match="is a directory"):
        Result.load(d, require_complete=False)
