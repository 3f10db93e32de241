"""The calibration study: its space, its score, its store, and the tiny variant end to end."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

from servofunnel.experiments.build import experiment_path, load_experiment, simulate_experiment
from servofunnel.paper.calibration import (
    FINDING_IDS,
    TIMING_TARGETS,
    evaluate_bench,
    run_calibration,
    score,
)
from servofunnel.paper.calibration_report import MECHANISM, write_report
from servofunnel.paper.calibration_space import (
    Axis,
    CalibrationError,
    Space,
    bench_id,
    load_calibration,
    unit_points,
)
from servofunnel.paper.findings import FB6_RUNS, PAPER_RUNS, evaluate_findings
from servofunnel.sim.bench.presets import MAX_OMEGA_H, torsional_bench


def test_axes_map_the_unit_interval_and_back():
    lin = Axis("Fc", 1.0, 3.0, reason="r")
    log = Axis("noise_std", 1e-3, 1e-1, "log", reason="r")
    ch = Axis("delay", choices=(0, 1, 2), reason="r")
    for x in (0.0, 0.25, 0.7, 1.0):
        assert lin.coordinate(lin.value(x)) == pytest.approx(x)
        assert log.coordinate(log.value(x)) == pytest.approx(x)
    assert log.value(0.5) == pytest.approx(1e-2)  # geometric middle
    assert [ch.value(x) for x in (0.0, 0.34, 0.99, 1.0)] == [0, 1, 2, 2]
    assert ch.value(ch.coordinate(1)) == 1


def test_space_turns_points_into_bench_keys():
    sp = Space(
        (
            Axis("I1_rel", 0.9, 1.1, reason="r"),
            Axis("Fc", 1.0, 3.0, reason="r"),
            Axis("Fs_ratio", 1.0, 1.5, reason="r"),
            Axis("drive", choices=("two_mass", "rotor_rotor_encoder"), reason="r"),
            Axis("hub_hz", 60.0, 700.0, reason="r"),
        )
    )
    v = sp.bench_values(
        {"I1_rel": 1.05, "Fc": 2.0, "Fs_ratio": 1.25, "drive": "two_mass", "hub_hz": 300.0}
    )
    assert v == {"I1": pytest.approx(0.136 * 1.05), "Fc": 2.0, "Fs": 2.5}
    v = sp.bench_values(
        {"I1_rel": 1.0, "Fc": 2.0, "Fs_ratio": 1.0, "drive": "rotor_rotor_encoder", "hub_hz": 700.0}
    )
    assert v["encoder"] == "rotor" and v["rotor_fraction"] == 0.25
    # substeps raised until the hub mode is resolved at 1 kHz: the bench accepts them
    assert 2 * math.pi * 1.05 * 700.0 * 1e-3 / v["substeps"] <= MAX_OMEGA_H
    torsional_bench(**v).blocks(1e-3)
    assert bench_id(v) == bench_id(dict(reversed(list(v.items()))))


def test_sobol_points_fill_the_cube():
    pts = unit_points(256, 3, seed=4)
    assert pts.shape == (256, 3) and np.all((pts >= 0) & (pts < 1))
    # balanced: every half of every axis holds half the points (a base-2 Sobol property)
    assert np.all(np.sum(pts < 0.5, axis=0) == 128)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('[[axis]]\nkey = "nope"\nlow = 0\nhigh = 1\nreason = "r"\n', r"axis\[0\]\.key"),
        ('[[axis]]\nkey = "Fc"\nlow = 1\nhigh = 2\n', r"axis\[0\]\.reason"),
        ('[[axis]]\nkey = "Fc"\nlow = 2\nhigh = 1\nreason = "r"\n', r"axis\[0\]: need finite"),
        ('[[axis]]\nkey = "Fc"\nlow = 0\nhigh = 1\nscale = "log"\nreason = "r"\n', "log scale"),
        ('screen = 0\n[[axis]]\nkey = "Fc"\nlow = 1\nhigh = 2\nreason = "r"\n', "screen"),
        ('bogus = 1\n[[axis]]\nkey = "Fc"\nlow = 1\nhigh = 2\nreason = "r"\n', "unknown key"),
        ("", "at least one"),
    ],
)
def test_study_file_errors_are_one_line(tmp_path, text, match):
    p = tmp_path / "s.toml"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match) as exc:
        load_calibration(p)
    assert "\n" not in str(exc.value)


def test_shipped_study_meets_the_issue():
    st = load_calibration("calibration")
    # the issue: >= 2,000 screened benches, each with every run and 5 seeds
    assert st.screen >= 2000 and st.seeds == 5 and st.screen_seeds == 5
    keys = set(st.space.names)
    for k in (
        "I1_rel",
        "I2_rel",
        "k_rel",
        "d_rel",
        "gain",
        "Fc",
        "Fs_ratio",
        "vs",
        "viscous",
        "cog_amplitude",
        "drive",
        "rotor_fraction",
        "hub_hz",
        "current_loop_hz",
        "current_loop_zeta",
        "delay",
        "noise_std",
        "counts_per_rev",
        "filter",
        "cutoff_hz",
    ):
        assert k in keys
    assert all(a.reason for a in st.space.axes)


def _rec(holds: bool, t1, t2) -> dict:
    return {
        "holds": {f: holds for f in FINDING_IDS},
        "error": None,
        "t_exit": {FB6_RUNS[0]: t1, FB6_RUNS[1]: t2},
    }


def test_score_counts_findings_and_rewards_the_paper_times():
    assert score([_rec(True, *TIMING_TARGETS)]) == pytest.approx(len(FINDING_IDS) + 1.0)
    assert score([_rec(False, None, None)]) == 0.0
    # 20 % off a target: the Gaussian term is exp(-1)
    assert score([_rec(False, 6.0, None)]) == pytest.approx(0.5 * math.exp(-1.0))
    assert score([_rec(True, None, None), _rec(False, None, None)]) == pytest.approx(
        len(FINDING_IDS) / 2
    )
    assert score([{"error": "BenchError: x", "holds": {}, "t_exit": {}}]) == 0.0


def test_evaluate_bench_agrees_with_the_experiment_path():
    # independent path: the shipped experiments simulated one by one
    runs = {n: simulate_experiment(load_experiment(experiment_path(n))) for n in PAPER_RUNS}
    want = {f.id: f.holds for f in evaluate_findings(runs)}
    got = evaluate_bench({}, 0)
    assert got["error"] is None and got["holds"] == want
    bad = evaluate_bench({"hub_hz": -1.0, "rotor_fraction": 0.2}, 0)
    assert bad["error"].startswith("BenchError") and bad["holds"] == {}


def test_tiny_calibration_runs_end_to_end_and_resumes(tmp_path):
    st = load_calibration("calibration_tiny")
    log = io.StringIO()
    res = run_calibration(st, tmp_path, jobs=1, stream=log)
    n_refine = st.cma_generations * st.cma_popsize
    assert len([e for e in res.benches if e.stage == "screen"]) == st.screen
    assert len(res.benches) <= st.screen + n_refine
    confirm = st.confirm * (st.seeds - st.screen_seeds)
    assert res.computed == st.screen * st.screen_seeds + confirm + n_refine * st.seeds
    assert res.best is not None and len(res.best.seeds) == st.seeds
    for e in res.benches:
        for rec in e.seeds.values():
            assert rec["error"] is None and set(rec["holds"]) == set(FINDING_IDS)
    path = write_report(res, tmp_path)
    a = json.loads((tmp_path / "calibration.json").read_text())
    assert set(a["screen"]["rates"]) == {*FINDING_IDS, MECHANISM}
    assert a["best"]["id"] == res.best.id
    assert "## Best bench" in open(path).read()
    assert (tmp_path / "figures" / "marginals.png").stat().st_size > 1000
    # resumed: nothing recomputed, the same candidates and the same best bench
    again = run_calibration(st, tmp_path, jobs=1, stream=io.StringIO())
    assert again.computed == 0
    assert {e.id for e in again.benches} == {e.id for e in res.benches}
    assert again.best.id == res.best.id
    # a killed study: drop the last batch file, only its bench-seeds are recomputed
    batches = sorted((tmp_path / "evaluations").glob("batch-*.json"))
    lost = len(json.loads(batches[-1].read_text()))
    batches[-1].unlink()
    resumed = run_calibration(st, tmp_path, jobs=1, stream=io.StringIO())
    assert resumed.computed == lost
