"""study-report on synthetic results: colour scales, number formats, label layout."""

from __future__ import annotations

import itertools
import math

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

from servofunnel.studies import StudyStore, expand, load_study, study_report
from servofunnel.studies.execute import METRICS
from servofunnel.studies.report import axis_columns, cell_table, grid_figures


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """The shipped sampling-rate study (252 runs) with made-up results: the combined
    controller's metrics are 1000 times the feedback's, so panels differ in scale."""
    out = tmp_path_factory.mktemp("report") / "s"
    plan = expand(load_study("sampling_rates"))
    store = StudyStore(out)
    store.start(plan)
    rng = np.random.default_rng(1)
    rows = []
    for r in plan.runs:
        scale = 1000.0 if r.labels["controller"] == "combined" else 1.0
        rows.append({"run_id": r.run_id, **r.labels, **r.values, "status": "ok",
                     **{m: scale * float(rng.uniform(1, 2)) for m in METRICS},
                     "t_left_funnel": math.nan, "t_end": 15.0, "t_event": math.nan,
                     "error": "", "wall_time": 0.1, "cpu_time": 0.1, "worker": "x:1"})
    store.write_part(rows)
    return out, store


def _figures(store):
    df = store.read()
    dfa, axes = axis_columns(df, store.manifest())
    return dict(grid_figures(cell_table(dfa, axes), axes, "s"))


def test_metric_maps_have_one_colour_scale_and_one_bar(synthetic):
    _, store = synthetic
    figs = _figures(store)
    for name in [f"metric_{m}.png" for m in METRICS] + ["stability.png"]:
        fig = figs[name]
        images = [im for ax in fig.axes for im in ax.get_images()]
        assert len(images) == 6, name  # 2 controllers x 3 encoder resolutions
        norms = {(im.norm.vmin, im.norm.vmax) for im in images}
        assert len(norms) == 1, (name, norms)  # one scale for every panel ...
        bars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
        assert len(bars) == 1, name  # ... and the one bar shows it
        vmin, vmax = norms.pop()
        data = np.concatenate([np.asarray(im.get_array()).ravel() for im in images])
        data = data[np.isfinite(data)]
        if name != "stability.png":  # the scale spans all panels' values (log10: 0 .. 3.3)
            assert vmin == pytest.approx(data.min()) and vmax == pytest.approx(data.max())
            assert vmax - vmin > 2.5
    matplotlib.pyplot.close("all")


def _boxes(fig):
    """Axis-aligned boxes (display units) of every label outside the heat-map cells."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    out = []
    for k, ax in enumerate(fig.axes):
        texts = [("title", ax.title), ("xlabel", ax.xaxis.label), ("ylabel", ax.yaxis.label)]
        texts += [("xtick", t) for t in ax.get_xticklabels()]
        texts += [("ytick", t) for t in ax.get_yticklabels()]
        for kind, t in texts:
            if t.get_visible() and t.get_text():
                out.append((k, kind, t.get_text(), t.get_window_extent(r)))
    if fig._suptitle is not None:
        out.append((-1, "suptitle", fig._suptitle.get_text(), fig._suptitle.get_window_extent(r)))
    return out


def test_labels_do_not_collide_in_the_two_row_layout(synthetic):
    _, store = synthetic
    for name, fig in _figures(store).items():
        boxes = _boxes(fig)
        clashes = []
        for a, b in itertools.combinations(boxes, 2):
            if a[0] == b[0] and a[1] == b[1]:  # neighbouring tick labels of one axis
                continue
            if a[3].overlaps(b[3]):
                clashes.append((a[:3], b[:3]))
        assert not clashes, (name, clashes[:5])
    matplotlib.pyplot.close("all")


def test_summary_prints_rates_and_counts_in_full(synthetic):
    out, _ = synthetic
    text = study_report(out)
    table = [ln for ln in text.splitlines() if ln.startswith("| ")]
    assert table[0].startswith("| controller | rate | funnel | bench.counts_per_rev | runs |")
    rows = [ln.split(" | ") for ln in table[1:]]
    assert {r[1] for r in rows} == {"250", "500", "1000", "2000", "5000", "10000", "20000"}
    assert {r[3] for r in rows} == {"1000", "10000", "100000"}
    assert {r[4] for r in rows} == {"1"}
    assert not any("e+" in ln for ln in table)


def test_monte_carlo_report_draws_distributions_with_every_status(tmp_path):
    doc = {"name": "mc", "base": "fb_P1_2kHz", "samples": 60, "seed": 2,
           "grid": [{"path": "rate", "values": [1000.0, 2000.0]}],
           "random": [{"path": "bench.Fc", "distribution": "uniform", "low": 1.5, "high": 2.5}]}
    plan = expand(load_study(doc))
    store = StudyStore(tmp_path / "s")
    store.start(plan)
    statuses = ["ok", "left_funnel", "invalid"]
    store.write_part([{"run_id": r.run_id, **r.values, "status": statuses[k % 3],
                       **{m: 0.01 * (k + 1) for m in METRICS}, "wall_time": 0.1,
                       "cpu_time": 0.1} for k, r in enumerate(plan.runs)])
    text = study_report(tmp_path / "s")
    assert "figures/distributions.png" in text
    assert "outcomes: invalid 40, left_funnel 40, ok 40" in text
    assert (tmp_path / "s" / "figures" / "distributions.png").stat().st_size > 10_000
