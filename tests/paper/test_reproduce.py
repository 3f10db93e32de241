"""``servofunnel reproduce``: every file written, consistent with the run directories."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

from servofunnel.errors import UserError
from servofunnel.experiments.build import list_experiments
from servofunnel.paper.findings import PAPER_RUNS, PAPER_TABLE, TABLE_COLUMNS, TABLE_RATES
from servofunnel.paper.reproduce import METRIC_KEYS, Progress, reproduce
from servofunnel.sim.results import Result

GRID = {"noise_std": (0.0,)}  # one extra setting: 14 more simulations, no new kernels


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    text = io.StringIO()
    summary = reproduce(
        out, jobs=2, sensitivity=True, sensitivity_grid=GRID, progress=False, stream=text
    )
    return out, summary, text.getvalue()


def _f(s: str) -> float:
    return float(s)


def test_every_file_is_written(done):
    out, summary, _ = done
    names = [n for n, _ in list_experiments()]
    for n in names:
        d = out / "runs" / n
        for f in ("timeseries.parquet", "run.json", "figure.png", "_COMPLETE"):
            assert (d / f).is_file(), d / f
    figs = {
        "group_feedforward",
        "group_feedback",
        "group_feedback_P6",
        "group_combined",
        "compare_1kHz",
        "funnel_overview",
        "performance_transient",
        "performance_stationary",
        "sensitivity",
    }
    for stem in figs:
        for ext in ("png", "pdf"):
            p = out / "figures" / f"{stem}.{ext}"
            assert p.is_file() and p.stat().st_size > 1000, p
    assert (out / "figures" / "group_feedback.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "figures" / "group_feedback.pdf").read_bytes()[:5] == b"%PDF-"
    for f in ("metrics.csv", "comparison.md", "sensitivity.csv", "report.html"):
        assert (out / f).is_file()
    assert not list(out.rglob(".*.tmp"))
    assert [r.name for r in summary.runs] == names


def test_metrics_csv_rows_equal_each_run_json(done):
    out, _, _ = done
    with open(out / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["name"] for r in rows] == [n for n, _ in list_experiments()]
    for row in rows:
        d = out / "runs" / row["name"]
        run = json.loads((d / "run.json").read_text())
        stored = Result.load_metrics(d)
        for k in METRIC_KEYS:
            a, b = _f(row[k]), stored[k]
            assert (math.isnan(a) and math.isnan(b)) or a == b, (row["name"], k, a, b)
        assert row["status"] == run["status"]
        assert _f(row["rate"]) == run["config"]["rate"]
        assert row["group"] == run["config"]["group"]
        exits = [ev["t"] for ev in run["events"] if ev["kind"] in ("left_funnel", "diverged")]
        if row["t_left_funnel"] == "":
            assert not exits and run["status"] == "ok"
        else:
            # the first sample outside the funnel, at or before the event that ended the run
            assert exits and _f(row["t_left_funnel"]) <= min(exits)
            res = Result.load(d)
            e = np.abs(np.asarray(res["e"]).reshape(len(res), -1)[:, 0])
            psi = np.asarray(res["psi"]).reshape(len(res), -1)[:, 0]
            k = int(np.flatnonzero(res.t == _f(row["t_left_funnel"]))[0])
            assert e[k] >= psi[k] and np.all(e[:k] < psi[:k])


def test_comparison_md_has_every_cell_and_finding(done):
    out, summary, _ = done
    text = (out / "comparison.md").read_text()
    table = [line for line in text.splitlines() if line.startswith("| ")]
    header = table[0]
    for col in TABLE_COLUMNS:
        assert col in header
    for rate in TABLE_RATES:
        (line,) = [ln for ln in table if ln.startswith(f"| {rate} |")]
        cells = line.split(" | ")[1:]
        assert len(cells) == len(TABLE_COLUMNS)
        for col, cell in zip(TABLE_COLUMNS, cells):
            assert PAPER_TABLE[(rate, col)] in cell
            assert "**runs:**" in cell and "**verdict:**" in cell
    for c in summary.cells:
        assert c.observed.replace("|", "\\|") in text
    for f in summary.findings:
        assert f"| {f.id} |" in text and f.verdict in text
    for r in summary.runs:
        assert f"| {r.name} | {r.status} |" in text


def test_sensitivity_outputs(done):
    out, summary, _ = done
    study = summary.sensitivity
    assert study is not None and study.n_runs == len(PAPER_RUNS)
    assert study.rows == [("noise_std", 0.0, False), ("noise_std", 0.01, True)]
    # the default row is the main runs' verdicts
    assert study.verdicts[1] == [f.holds for f in summary.findings]
    with open(out / "sensitivity.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["parameter"], float(r["value"]), r["default"]) for r in rows] == [
        ("noise_std", 0.0, "0"),
        ("noise_std", 0.01, "1"),
    ]
    assert rows[1]["F1"] == ("holds" if summary.findings[0].holds else "fails")


def test_summary_printed(done):
    _, summary, text = done
    for r in summary.runs:
        assert r.name in text
    for f in summary.findings:
        assert f"{f.id} {f.verdict}" in text
    assert "main runs:" in text and "total:" in text


def test_report_html_is_self_contained(done):
    out, _, _ = done
    html = (out / "report.html").read_text()
    assert html.count("<img ") >= 9
    assert 'src="http' not in html and "href=" not in html
    for tid in ('id="comparison"', 'id="metrics"', 'id="bench"', 'id="sensitivity"'):
        assert tid in html
    assert "inferred: hypothesis" in html  # the bench table carries the sources


def test_subset_and_errors(tmp_path):
    with pytest.raises(UserError, match="unknown"):
        reproduce(tmp_path, experiments=["no_such_run"], progress=False, stream=io.StringIO())
    with pytest.raises(UserError, match="jobs"):
        reproduce(tmp_path, jobs=-1, progress=False, stream=io.StringIO())
    with pytest.raises(UserError, match="bench value"):
        reproduce(
            tmp_path,
            experiments=["ffw_P5_1kHz"],
            sensitivity_grid={"nope": (1,)},
            progress=False,
            stream=io.StringIO(),
        )
    s = reproduce(
        tmp_path,
        jobs=1,
        sensitivity=False,
        experiments=["ffw_P5_1kHz"],
        progress=False,
        stream=io.StringIO(),
    )
    assert [r.name for r in s.runs] == ["ffw_P5_1kHz"] and s.findings == [] and s.cells == []
    assert (tmp_path / "metrics.csv").is_file() and (tmp_path / "report.html").is_file()
    assert not (tmp_path / "comparison.md").exists()  # the table needs every run


class _Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self._tty = tty

    def isatty(self) -> bool:
        return self._tty


def test_progress_bar():
    s = _Stream(tty=False)
    p = Progress(8, "x", stream=s)
    for _ in range(8):
        p.update()
    p.close()
    lines = s.getvalue().splitlines()
    assert [ln.split("] ")[1].split()[0] for ln in lines] == ["0/8", "2/8", "4/8", "6/8", "8/8"]
    s = _Stream(tty=True)
    p = Progress(3, "y", stream=s)
    p.update(5)  # clipped to the total
    p.close()
    frames = s.getvalue().split("\r")
    assert frames[0] == "" and frames[1].startswith("y [") and " 0/3 " in frames[1]
    assert " 3/3 " in frames[-1] and frames[-1].endswith(" s\n")
    with pytest.raises(ValueError, match="total"):
        Progress(-1, "z")
    quiet = _Stream(tty=True)
    Progress(2, "q", stream=quiet, enabled=False).close()
    assert quiet.getvalue() == ""


def test_a_reproduction_is_marked_complete_last_and_show_says_so(done, tmp_path):
    import shutil

    from servofunnel.experiments.runs import show_run
    from servofunnel.sim.files import check_complete

    out, _, _ = done
    assert check_complete(out) is None
    assert "state: complete" in show_run(out)
    # an interrupted rewrite (report rewritten, marker gone) is told apart from a complete one
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "report.html").write_text("half", encoding="utf-8")
    assert check_complete(copy) is not None
    assert "state: incomplete" in show_run(copy)
