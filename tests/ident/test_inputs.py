"""identify's input checks: parameter names and bounds, files, sampling, gaps, NaN rows."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.ident.data import Record, load_record, segments
from servofunnel.ident.identify import bench_values, nrmse
from servofunnel.ident.params import IdentError, parse_bounds, parse_params


def test_params_defaults_from_the_bench_and_aliases():
    vals = bench_values({"I1": 0.2, "Fc": 1.5})
    specs = parse_params("I1,gain,friction.Fc,delay", vals)
    assert [s.name for s in specs] == ["I1", "actuator.gain", "friction.Fc", "delay"]
    assert specs[0].init == 0.2 and specs[2].init == 1.5 and specs[1].init == 12.5
    assert specs[0].lower == pytest.approx(0.02) and specs[0].upper == pytest.approx(2.0)
    assert (specs[3].lower, specs[3].upper) == (0.0, 3.0)  # preset delay 1 +- 2, not below 0
    assert specs[3].integer and not specs[0].integer


@pytest.mark.parametrize(
    "names, kw, match",
    [
        ("I1,mass", {}, "unknown parameter 'mass'; known: I1, I2"),
        ("I1,I1", {}, "named twice: I1"),
        ("", {}, "name at least one parameter"),
        ("I1", {"init": {"k": 3.0}}, "--init: k not among the fitted"),
        (
            "I1",
            {"bounds": {"I1": (0.2, 0.3)}},
            r"initial value 0.136 outside its bounds \[0.2, 0.3\]",
        ),
        ("I1", {"bounds": {"I1": (0.3, 0.2)}}, "lower 0.3 > upper 0.2"),
        ("k", {"bounds": {"k": (0.0, 50.0)}}, "lower bound must be > 0"),
        ("delay", {"init": {"delay": 1.5}}, "integer >= 0"),
    ],
)
def test_bad_parameters_one_line(names, kw, match):
    with pytest.raises(IdentError, match=match) as exc:
        parse_params(names, bench_values(None), **kw)
    assert "\n" not in str(exc.value)


def test_bad_bounds_and_bench_keys():
    with pytest.raises(IdentError, match="expected NAME=LO:HI"):
        parse_bounds(["I1=0.1"])
    with pytest.raises(IdentError, match="unknown key"):
        bench_values({"mass": 1.0})
    with pytest.raises(IdentError, match=r"--bench: bench\.I1: must be > 0, got -1\.0"):
        bench_values({"I1": -1.0})
    with pytest.raises(IdentError, match="preset must be 'torsional'"):
        bench_values({"preset": "custom"})


def test_bench_file_written_by_identify_reads_back(tmp_path):
    f = tmp_path / "bench.toml"
    f.write_text('# fitted\n[bench]\npreset = "torsional"\nI1 = 0.2\nlag = 0.0\ndelay = 3\n')
    vals = bench_values(f)
    assert vals["I1"] == 0.2 and vals["lag"] is None and vals["delay"] == 3 and vals["k"] == 33.6
    (tmp_path / "nob.toml").write_text("rate = 1.0\n")
    with pytest.raises(IdentError, match="no \\[bench\\] table"):
        bench_values(tmp_path / "nob.toml")


def _write_csv(path, t, u, y, names=("t", "u", "y")):
    import pandas as pd

    pd.DataFrame({names[0]: t, names[1]: u, names[2]: y}).to_csv(path, index=False)


def test_csv_gap_and_nan_rows_are_excluded_and_reported(tmp_path):
    t = np.arange(1000) * 1e-3
    u, y = np.sin(t), np.cos(t)
    y[300:305] = np.nan
    keep = np.r_[0:600, 610:1000]  # 10 rows missing: a gap of 10 samples
    f = tmp_path / "log.csv"
    _write_csv(f, t[keep], u[keep], y[keep])
    rec = load_record(f)
    assert rec.n == 1000 and rec.dt == pytest.approx(1e-3)
    assert np.isnan(rec.y[600:610]).all() and np.isnan(rec.u[600:610]).all()
    assert any("gap: 10 missing sample(s) after t = 0.599" in n for n in rec.notes)
    assert any("excluded: 5 row(s)" in n and "0.3 .. 0.304" in n for n in rec.notes)
    segs, notes = segments(rec, delay=2, min_length=50)
    # delay 2: after the gap (no command) the applied command of 2 more rows is unknown;
    # after the NaN outputs (commands known) the fit resumes at once
    assert segs == [(0, 300), (305, 600), (612, 1000)]
    assert notes == []
    segs, notes = segments(rec, delay=0, min_length=50)
    assert segs == [(0, 300), (305, 600), (610, 1000)]
    segs, notes = segments(rec, delay=0, min_length=300)
    assert (305, 600) not in segs and "shorter than 300" in notes[0]


def test_non_uniform_time_and_missing_columns(tmp_path):
    t = np.arange(100) * 1e-3
    t[50:] += 3e-4
    f = tmp_path / "bad.csv"
    _write_csv(f, t, t, t)
    with pytest.raises(IdentError, match=r"non-uniform time: step 0\.0013 s at t = 0\.049"):
        load_record(f)
    g = tmp_path / "named.csv"
    _write_csv(g, np.arange(100) * 1e-3, t, t, names=("time", "cmd", "vel"))
    with pytest.raises(IdentError, match=r"no column 't' for the time.*--columns t=NAME"):
        load_record(g)
    rec = load_record(g, {"t": "time", "u": "cmd", "y": "vel"})
    assert rec.n == 100
    h = tmp_path / "back.csv"
    _write_csv(h, t[::-1], t, t)
    with pytest.raises(IdentError, match="time must increase"):
        load_record(h)
    with pytest.raises(IdentError, match="no such run directory or file"):
        load_record(tmp_path / "missing.csv")
    with pytest.raises(IdentError, match="unknown file type"):
        (tmp_path / "x.xlsx").write_text("")
        load_record(tmp_path / "x.xlsx")


def test_mat_and_parquet_equal_csv(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq
    from scipy.io import savemat

    t = np.arange(200) * 5e-4
    u, y = np.sin(3 * t), np.cos(5 * t)
    savemat(tmp_path / "a.mat", {"t": t, "u": u, "y": y})
    pq.write_table(pa.table({"t": t, "u": u, "y": y}), tmp_path / "a.parquet")
    _write_csv(tmp_path / "a.csv", t, u, y)
    recs = [load_record(tmp_path / f"a.{e}") for e in ("mat", "parquet", "csv")]
    for r in recs:
        assert r.dt == pytest.approx(5e-4)
        np.testing.assert_allclose(r.y, y, rtol=0, atol=1e-15)


def test_nrmse():
    y = np.array([1.0, 2.0, 3.0, np.nan])
    assert nrmse(y, y) == 0.0
    assert nrmse(y, np.full(4, 2.0)) == pytest.approx(1.0)  # the mean: no better than it
    assert Record("r", 1.0, np.arange(3.0), np.zeros(3), np.zeros(3)).n == 3


def _short_log(seconds=3.0, rate=1000.0):
    from servofunnel.core.reference import MultisineReference
    from servofunnel.experiments.excitation import OpenLoopInput
    from servofunnel.sim.bench import torsional_bench
    from servofunnel.sim.simulator import Simulator

    sig = MultisineReference.schroeder(0.5, 30.0, 20, 0.1)
    res = Simulator(torsional_bench(k=36.0), OpenLoopInput(sig), rate).run(seconds, seed=0)
    return Record(f"log{rate:g}", 1.0 / rate, res.t, np.asarray(res["u"]), np.asarray(res["y"]))


def test_estimate_on_a_bound_is_flagged():
    from servofunnel.ident import identify

    res = identify([_short_log()], "k", bounds={"k": (30.0, 34.0)}, smoothing=0.01, figure=False)
    assert res.status == "flagged"
    assert any("k = 34 is on a bound [30, 34]" in f for f in res.flags), res.flags


def test_runs_of_different_rates_refused():
    from servofunnel.ident import identify

    with pytest.raises(IdentError, match=r"sampling period 0\.0005 s differs from 0\.001 s"):
        identify([_short_log(), _short_log(1.0, 2000.0)], "k")


def test_exact_and_quasi_newton_hessians_agree():
    """IPOPT with CasADi's exact Hessian and with L-BFGS reach the same optimum."""
    from servofunnel.ident import identify

    log = _short_log(2.0)
    kw = {"bench": {"k": 33.0}, "smoothing": 0.01, "figure": False}
    a = identify([log], "k,d", hessian="exact", **kw)
    b = identify([log], "k,d", hessian="limited-memory", **kw)
    assert a.status == b.status == "ok"
    for name in ("k", "d"):  # the same optimum to a small fraction of the standard error
        assert abs(a.estimates[name] - b.estimates[name]) <= 0.2 * a.std_error[name]
    assert a.estimates["k"] == pytest.approx(36.0, rel=2e-3)


def test_fit_leaves_nothing_in_the_working_directory(tmp_path, monkeypatch):
    """CasADi's JIT writes its generated code into the working directory; none stays."""
    from servofunnel.ident import identify

    log = _short_log()
    monkeypatch.chdir(tmp_path)
    res = identify([log], "k", smoothing=0.01, figure=False)
    assert res.estimates["k"] == pytest.approx(36.0, rel=2e-3)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_fit_in_a_read_only_working_directory(tmp_path, monkeypatch):
    """Where CasADi cannot write its code, the fit runs uncompiled (warned), same optimum."""
    import os

    from servofunnel.ident import identify

    log = _short_log()
    monkeypatch.chdir(tmp_path)
    compiled = identify([log], "k", smoothing=0.01, figure=False)
    real_access = os.access
    monkeypatch.setattr(
        os, "access", lambda p, mode, **kw: False if mode == os.W_OK else real_access(p, mode)
    )
    with pytest.warns(RuntimeWarning, match="not writable.*not compiled"):
        plain = identify([log], "k", smoothing=0.01, figure=False)
    assert plain.estimates["k"] == pytest.approx(compiled.estimates["k"], rel=1e-8)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
