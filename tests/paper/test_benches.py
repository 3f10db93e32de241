"""The documented and the shipped calibrated (or closest) bench side by side; the README."""

from __future__ import annotations

from pathlib import Path

import pytest

from servofunnel.errors import UserError
from servofunnel.paper.benches import (
    README_BEGIN,
    README_END,
    load_shipped_bench,
    readme_block,
    run_side_by_side,
    side_by_side_html,
    side_by_side_markdown,
    table_rows,
    update_readme,
    what_reproduces,
)
from servofunnel.paper.calibration import simulate_paper_runs
from servofunnel.paper.findings import evaluate_findings

README = Path(__file__).resolve().parents[2] / "README.md"
SHIPPED = load_shipped_bench()
RECORD = {
    "label": "closest",
    "study": "calibration.toml",
    "seed": 1,
    "id": "0123456789abcdef",
    "values": {"Fc": 2.5, "counts_per_rev": 40000.0},
    "source": "calibrated to the paper's findings by study calibration.toml, seed 1",
}


@pytest.fixture(scope="module")
def side_one_seed():
    return run_side_by_side(RECORD, seeds=1)


def test_side_by_side_runs_both_benches(side_one_seed):
    side = side_one_seed
    assert side.label == "closest" and set(side.runs) == {"documented", "closest"}
    # independent path: the second bench's findings directly from its runs
    want = [f.holds for f in evaluate_findings(simulate_paper_runs(RECORD["values"], 0))]
    assert [f.holds for f in side.second] == want
    assert all(f.n_seeds == 1 for f in side.documented + side.second)
    md = side_by_side_markdown(side)
    assert "| F14 |" in md and "counts_per_rev | 40000.0" in md
    rows = table_rows(side)
    assert [r for r, _ in rows] == ["2 kHz", "1 kHz"] and all(len(c) == 3 for _, c in rows)
    assert "| 1 kHz |" in md
    html = side_by_side_html(side, {})
    assert "The documented and the closest bench" in html and html.count("<tr>") >= 14 + 2


def test_what_reproduces_is_written_from_the_results(side_one_seed):
    text = what_reproduces(side_one_seed)
    n_doc = sum(f.holds for f in side_one_seed.documented)
    assert f"none tuned) {n_doc} of 14 hold" in text.replace("\n", " ")
    assert "0123456789abcdef" in text and "No bench of the study" in text.replace("\n", " ")
    assert max(len(line) for line in text.splitlines()) <= 100


def test_update_readme_replaces_only_the_generated_block(tmp_path):
    p = tmp_path / "README.md"
    p.write_text(f"# x\n\nbefore\n\n{README_BEGIN}\nold text\n{README_END}\n\nafter\n")
    assert update_readme(p, "new\ntext")
    assert p.read_text() == f"# x\n\nbefore\n\n{README_BEGIN}\nnew\ntext\n{README_END}\n\nafter\n"
    assert readme_block(p) == "new\ntext"
    assert not update_readme(p, "new\ntext")
    p.write_text("no markers\n")
    with pytest.raises(UserError, match="what-reproduces"):
        update_readme(p, "x")


def test_bad_record_is_one_line(tmp_path):
    p = tmp_path / "r.json"
    p.write_text('{"label": "closest"}')
    with pytest.raises(UserError, match="lacks 'study'"):
        load_shipped_bench(p)
    assert load_shipped_bench(tmp_path / "none.json") is None


@pytest.fixture(scope="module")
def shipped_side():
    if SHIPPED is None:
        pytest.skip("no calibration record shipped")
    return run_side_by_side(SHIPPED)


def test_readme_paragraph_agrees_with_the_results(shipped_side):
    assert readme_block(README) == what_reproduces(shipped_side), (
        "README out of date: python -m servofunnel.paper.benches readme README.md"
    )


def test_shipped_bench_reproduces_its_study_verdicts(shipped_side):
    # the robust verdicts on the shipped bench are those the calibration study found
    got = {f.id: f.holds for f in shipped_side.second}
    assert got == SHIPPED["robust"]
    for f in shipped_side.second:
        assert f.n_holds == SHIPPED["n_holds"][f.id], f.id
