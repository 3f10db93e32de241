"""Studies: schema errors, plan expansion and run ids, cached simulation, store, resume."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.cli.studies import main as study_main
from servofunnel.config.schema import ConfigError
from servofunnel.experiments.build import load_experiment, simulate_experiment
from servofunnel.studies import StudyStore, expand, load_study, run_study, study_report
from servofunnel.studies.execute import METRICS, Progress, clear_cache, simulate_cached
from servofunnel.studies.plan import batches

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def small_study(**extra) -> dict:
    """Feedback only, P_fb1 vs P_fb6, two rates, 2 s runs (4 runs, x repeats)."""
    doc = {
        "name": "small",
        "base": "fb_P1_2kHz",
        "set": {"duration": 2.0},
        "grid": [
            {"path": "rate", "values": [1000.0, 2000.0]},
            {
                "name": "funnel",
                "paths": ["controller.feedback.funnel.q"],
                "values": [[0.1], [0.3]],
                "labels": ["P_fb1", "P_fb6"],
            },
        ],
    }
    doc.update(extra)
    return doc


def write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------------ bad study files
B = 'base = "fb_P1_2kHz"\n'
R = B + 'samples = 3\n[[random]]\npath = "bench.Fc"\n'
BAD = {
    "unknown path": (
        B + '[[grid]]\npath = "controller.fundel.c"\nvalues = [1.0]\n',
        "controller.fundel: unknown key",
    ),
    "empty axis": (
        B + '[[grid]]\npath = "rate"\nvalues = []\n',
        "grid[0].values: must not be empty",
    ),
    "bad std": (
        R + 'distribution = "normal"\nmean = 2.0\nstd = -1.0\n',
        "random[0].std: must be > 0",
    ),
    "bad uniform": (
        R + 'distribution = "uniform"\nlow = 2.0\nhigh = 1.0\n',
        "random[0].high: must be > low",
    ),
    "unknown distribution": (
        R + 'distribution = "cauchy"\n',
        "random[0].distribution: must be one of",
    ),
    "random without samples": (
        B + '[[random]]\npath = "bench.Fc"\n'
        'distribution = "lognormal"\nmedian = 2.0\nsigma = 0.1\n',
        "samples: must be >= 1",
    ),
    "value out of range": (
        B + '[[grid]]\npath = "rate"\nvalues = [1000.0, -5.0]\n',
        "grid point rate=-5.0: rate: must be in (0, 1000000]",
    ),
    "unknown random path": (
        B + 'samples = 2\n[[random]]\npath = "bench.Fcc"\n'
        'distribution = "uniform"\nlow = 1.0\nhigh = 2.0\n',
        "did you mean 'Fc'",
    ),
    "no base": ('[[grid]]\npath = "rate"\nvalues = [1.0]\n', "base: required"),
    "unknown key": (B + "repeat = 3\n", "repeat: unknown key"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_study_file_one_line_exit_2(case, tmp_path, capsys):
    text, expected = BAD[case]
    f = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        expand(load_study(f))
    assert expected in str(info.value)
    capsys.readouterr()
    code = study_main(["study", str(f), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert expected in lines[0] and str(f) in lines[0]


def test_main_cli_has_study_command_when_integrated(tmp_path):
    """The main ``servofunnel`` CLI maps a bad study file to exit 2 (once cli.py adds it)."""
    from servofunnel import cli

    f = write(tmp_path, BAD["empty axis"][0])
    try:
        code = cli.main(["study", str(f), "--out", str(tmp_path / "o")])
    except SystemExit as exc:  # argparse: unknown command -> not integrated yet
        pytest.skip(f"servofunnel.cli.main has no 'study' command yet (exit {exc.code})")
    assert code == 2


# ------------------------------------------------------------------ plan
def test_plan_size_columns_and_stable_ids():
    study = load_study(small_study(repeats=3))
    plan = expand(study)
    assert len(plan) == 2 * 2 * 3
    assert plan.value_columns == ("rate", "controller.feedback.funnel.q", "seed")
    assert plan.label_columns == ("funnel",)
    assert len(set(plan.ids)) == len(plan)
    assert expand(load_study(small_study(repeats=3))).ids == plan.ids
    # growing the study keeps every old run id
    grown = expand(load_study(small_study(repeats=4)))
    assert set(plan.ids) <= set(grown.ids)
    seeds = sorted({r.values["seed"] for r in plan.runs})
    assert seeds == [0, 1, 2]
    q = {(r.labels["funnel"], r.values["controller.feedback.funnel.q"]) for r in plan.runs}
    assert q == {("P_fb1", 0.1), ("P_fb6", 0.3)}


def test_cases_unset_optional_table_and_resolved_columns():
    doc = small_study()
    doc["base"] = "combined_P6_2kHz"
    doc["grid"] = [
        {
            "name": "controller",
            "cases": [
                {"label": "feedback", "unset": ["controller.feedforward"]},
                {"label": "combined", "set": {"controller.feedforward.f_act": 0.1}},
            ],
        }
    ]
    plan = expand(load_study(doc))
    by = {r.labels["controller"]: r for r in plan.runs}
    fb = load_experiment(by["feedback"].doc).config
    cb = load_experiment(by["combined"].doc).config
    assert fb["controller"]["feedforward"] is None
    assert cb["controller"]["feedforward"]["f_act"] == 0.1
    assert by["feedback"].values["controller.feedforward.f_act"] is None


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 12), extra=st.integers(0, 8), seed=st.integers(0, 2**31))
def test_draws_stable_when_samples_grow_and_within_support(n, extra, seed):
    def doc(samples):
        return {
            "base": "fb_P1_2kHz",
            "samples": samples,
            "seed": seed,
            "random": [
                {"path": "bench.Fc", "distribution": "uniform", "low": 1.0, "high": 3.0},
                {
                    "path": "controller.feedback.funnel.c",
                    "distribution": "lognormal",
                    "median": 0.4,
                    "sigma": 0.2,
                },
            ],
        }

    a = expand(load_study(doc(n)), check=False)
    b = expand(load_study(doc(n + extra)), check=False)
    assert b.ids[:n] == a.ids
    assert [r.values for r in b.runs[:n]] == [r.values for r in a.runs]
    fc = np.array([r.values["bench.Fc"] for r in b.runs])
    c = np.array([r.values["controller.feedback.funnel.c"] for r in b.runs])
    assert np.all((fc >= 1.0) & (fc < 3.0)) and np.all(c > 0)


def test_draw_statistics_match_the_distribution():
    doc = {
        "base": "fb_P1_2kHz",
        "samples": 4000,
        "seed": 7,
        "random": [
            {"path": "bench.Fc", "distribution": "normal", "mean": 2.0, "std": 0.25},
            {"path": "bench.I1", "distribution": "lognormal", "median": 0.136, "sigma": 0.1},
        ],
    }
    plan = expand(load_study(doc), check=False)
    fc = np.array([r.values["bench.Fc"] for r in plan.runs])
    i1 = np.array([r.values["bench.I1"] for r in plan.runs])
    # 4000 draws: standard errors 0.004 (mean), 0.003 (std), 0.0016 (mean of log)
    assert abs(fc.mean() - 2.0) < 0.02 and abs(fc.std() - 0.25) < 0.015
    assert abs(np.log(i1).mean() - np.log(0.136)) < 0.008
    assert abs(np.log(i1).std() - 0.1) < 0.006


def test_batches_keep_structures_together_and_cover_every_run():
    plan = expand(load_study("sampling_rates"))
    groups = batches(plan.runs, workers=2)
    ids = [r.run_id for g in groups for r in g]
    assert sorted(ids) == sorted(plan.ids)
    mixed = sum(1 for g in groups if len({r.key for r in g}) > 1)
    assert mixed <= len({r.key for r in plan.runs})  # at most one seam per structure
    assert all(len(g) >= 1 for g in groups)
    assert [len(g) for g in batches(plan.runs, workers=2, batch_size=10)][:-1] == [10] * (
        len(plan) // 10 - (len(plan) % 10 == 0)
    )


# ------------------------------------------------------------------ cached simulation
@pytest.mark.parametrize("base", ["fb_P6_2kHz", "combined_P6_2kHz"])
def test_cached_simulator_is_bit_identical_to_a_fresh_run(base):
    clear_cache()
    for ov in (
        ["bench.Fc=2.0"],
        ["bench.Fc=1.2", "bench.I1=0.15"],
        ["seed=5"],
        ["controller.feedback.funnel.c=0.45", "bench.noise_std=0.03"],
    ):
        exp = load_experiment(base, ["duration=2.0", *ov])
        a = simulate_cached(exp.config)
        b = simulate_experiment(exp)
        assert a.status == b.status
        assert set(a.signals) == set(b.signals)
        for k in b.signals:
            assert np.array_equal(a.signals[k], b.signals[k], equal_nan=True), (ov, k)


# ------------------------------------------------------------------ store, resume, failures
def test_run_study_store_resume_and_failed_runs(tmp_path):
    doc = small_study(
        samples=2, random=[{"path": "bench.I1", "distribution": "normal", "mean": 0.0, "std": 0.05}]
    )
    out = tmp_path / "out"
    s1 = run_study(doc, out, workers=1, progress=None)
    plan = expand(load_study(doc))
    assert s1.total == len(plan) == 8 and s1.computed == 8
    df = StudyStore(out).read()
    assert sorted(df["run_id"]) == sorted(plan.ids)
    for c in (
        "rate",
        "controller.feedback.funnel.q",
        "bench.I1",
        "funnel",
        "status",
        *METRICS,
        "t_left_funnel",
        "error",
        "run_id",
        "wall_time",
    ):
        assert c in df.columns
    # I1 drawn around 0: negative draws are invalid configs, recorded with their error
    bad = df[df["bench.I1"] <= 0]
    good = df[df["bench.I1"] > 0]
    assert (bad["status"] == "invalid").all()
    assert bad["error"].str.contains("bench.I1: must be > 0").all()
    assert (good["status"] != "invalid").all()
    s2 = run_study(doc, out, workers=1, progress=None)
    assert s2.computed == 0 and s2.skipped == 8
    assert len(StudyStore(out).read()) == 8


def test_study_metrics_equal_single_experiment_runs(tmp_path):
    doc = small_study()
    out = tmp_path / "o"
    run_study(doc, out, workers=2, progress=None)
    df = StudyStore(out).read()
    for _, row in df.iterrows():
        q = row["controller.feedback.funnel.q"]
        exp = load_experiment(
            "fb_P1_2kHz",
            ["duration=2.0", f"rate={row['rate']!r}", f"controller.feedback.funnel.q={q!r}"],
        )
        res = simulate_experiment(exp)
        assert row["status"] == res.status
        for m, v in res.metrics().items():
            assert (math.isnan(v) and math.isnan(row[m])) or row[m] == v


def test_report_figures_and_summary(tmp_path):
    out = tmp_path / "o"
    run_study(small_study(), out, workers=1, progress=None)
    text = study_report(out)
    assert "runs: 4 of 4 done" in text
    for f in ("stability.png", "metric_e_sum_t.png"):
        assert (out / "figures" / f).stat().st_size > 1000
    assert "| rate | funnel |" in text


def test_progress_line_has_rate_and_eta():
    now = [100.0]
    p = Progress(10, done=5, stream=None, clock=lambda: now[0])
    now[0] += 2.0  # 4 runs in 2 s: 2 runs/s, 6 left -> 3 s
    p.update(4, failed=1)
    line = p.line()
    assert "4/10 runs" in line and "5 already done" in line and "1 failed" in line
    assert "2.0 runs/s" in line and "ETA 00:03" in line and "elapsed 00:02" in line


def test_killed_study_resumes_without_loss_or_duplicates(tmp_path):
    """SIGKILL the study (and its workers) after some parts are written, then resume."""
    text = "\n".join(
        [
            'name = "killme"',
            'base = "fb_P1_2kHz"',
            "repeats = 10",
            "batch_size = 1",
            "set = { duration = 2.0 }",
            "[[grid]]",
            'path = "rate"',
            "values = [1000.0, 2000.0]",
            "[[grid]]",
            'name = "funnel"',
            'paths = ["controller.feedback.funnel.q"]',
            "values = [[0.1], [0.3]]",
            'labels = ["P_fb1", "P_fb6"]',
            "",
        ]
    )
    f = write(tmp_path, text)
    plan = expand(load_study(f))
    assert len(plan) == 40  # one part per run
    out = tmp_path / "out"
    cmd = [
        PY,
        "-m",
        "servofunnel.cli.studies",
        "study",
        str(f),
        "--out",
        str(out),
        "--workers",
        "2",
        "--quiet",
    ]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    parts = out / "parts"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if parts.is_dir() and len(list(parts.glob("part-*.parquet"))) >= 3:
                break
            time.sleep(0.005)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    n_before = len(list(parts.glob("part-*.parquet")))
    assert 1 <= n_before < len(plan), "the study was not interrupted midway"
    done_before = StudyStore(out).done_ids()
    s = run_study(f, out, workers=2, progress=None)
    assert s.skipped == len(done_before) and s.computed == len(plan) - len(done_before)
    rows = [
        rid
        for p in StudyStore(out).part_files()  # parts and merged parts
        for rid in pq.read_table(p, columns=["run_id"]).column("run_id").to_pylist()
    ]
    assert len(rows) == len(plan)  # nothing computed twice
    assert set(rows) == set(plan.ids)  # nothing lost


def test_study_row_equals_servofunnel_run_with_non_default_metric_windows(tmp_path):
    """Windows 0-2 / 2-3 s: the study row's metrics are those of ``servofunnel run``."""
    import json

    from servofunnel import cli

    doc = small_study(set={"duration": 3.0, "transient": [0.0, 2.0], "stationary": [2.0, 3.0]})
    doc["grid"] = doc["grid"][:1]  # two rates
    out = tmp_path / "o"
    run_study(doc, out, workers=1, progress=None)
    df = StudyStore(out).read()
    assert len(df) == 2
    for _, row in df.iterrows():
        run_dir = tmp_path / f"run_{row['rate']:g}"
        code = cli.main(["run", "fb_P1_2kHz", "--out", str(run_dir), "--no-figure",
                         "--set", "duration=3.0", "--set", "transient=[0.0, 2.0]",
                         "--set", "stationary=[2.0, 3.0]", "--set", f"rate={row['rate']!r}"])
        assert code in (0, 1)
        ref = json.loads((run_dir / "run.json").read_text())
        assert row["status"] == ref["status"]
        for m in METRICS:
            want = ref["metrics"][m]
            want = math.nan if want is None else want
            assert math.isfinite(want), (m, want)  # every window holds samples
            assert row[m] == pytest.approx(want, rel=1e-12, abs=0.0), m
