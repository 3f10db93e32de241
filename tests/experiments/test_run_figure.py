"""The run figure (``figure.png``): the reused figure draws the pixels of a new one."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from servofunnel.experiments import runs
from servofunnel.sim.results import Event, Result


def _results() -> list[tuple[str, Result]]:
    """Runs that differ in every way the figure shows, drawn one after another."""
    t = np.linspace(0.0, 3.0, 3001)
    psi = 2.0 * np.exp(-t) + 0.1
    e = 0.5 * np.sin(7 * t) * np.exp(-0.5 * t)
    out = Event(t=2.5, kind="left_funnel", message="e left the funnel", values={"e": 0.3})
    big = Result(
        t,
        {
            "u": 40.0 * np.cos(3 * t),
            "u_ffw": 30.0 * np.cos(3 * t),
            "u_fb": 10.0 * np.sin(9 * t),
            "y": np.sin(t),
            "y_ref": np.sin(t) + e,
            "e": e,
            "psi": psi,
        },
        status="left_funnel",
        events=[out],
    )
    # no psi, no events, a two-column output, small values (other ticks and limits)
    t2 = np.linspace(0.0, 12.0, 1201)
    small = Result(
        t2,
        {"u": 1e-3 * t2, "y": np.c_[np.cos(t2), np.sin(t2)], "e": 1e-4 * np.cos(t2)},
    )
    # only an output: two panels without lines or legend
    only_y = Result(t2, {"y": -5.0 + t2**2})
    return [("big", big), ("small", small), ("only_y", only_y), ("big again", big)]


def _fresh_png(res: Result, name: str) -> np.ndarray:
    fig = res.plot()
    fig.suptitle(f"{name}: {res.status}")
    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png")
    plt.close(fig)
    buf.seek(0)
    return mpimg.imread(buf, format="png")


def test_reused_run_figure_has_the_pixels_of_a_new_one(tmp_path: Path) -> None:
    for i, (name, res) in enumerate(_results()):
        path = tmp_path / f"{i}.png"
        runs._draw(res, name, path)
        got = mpimg.imread(path)
        want = _fresh_png(res, name)
        assert got.shape == want.shape
        assert np.array_equal(got, want), f"{name}: {np.count_nonzero(got != want)} values differ"
    # the figure really was reused (else this test proves nothing about the reuse)
    assert len(runs._figures) == 1


def test_run_figure_shows_the_run(tmp_path: Path) -> None:
    name, res = _results()[0]
    runs._draw(res, name, tmp_path / "f.png")
    fig = next(iter(runs._figures.values()))
    ax_u, ax_y, ax_e = fig.axes
    assert [ln.get_label() for ln in ax_u.lines[:3]] == ["u", "u_ffw", "u_fb"]
    assert (ax_y.get_ylabel(), ax_e.get_ylabel()) == ("output", "error")
    assert fig._suptitle.get_text() == "big: left_funnel"
    assert ax_u.get_ylim()[1] >= 40.0 * 0.99  # autoscaled to this run, not a previous one
    img = mpimg.imread(tmp_path / "f.png")
    assert img.shape[:2] == (round(7.2 * 110), 8 * 110)


def test_a_failed_drawing_is_not_reused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    name, res = _results()[1]
    runs._draw(res, name, tmp_path / "a.png")
    before = next(iter(runs._figures.values()))

    def broken(self: Result, axes: object = None, signals: object = None) -> None:
        raise RuntimeError("drawing failed")

    monkeypatch.setattr(Result, "plot", broken)
    with pytest.raises(RuntimeError, match="drawing failed"):
        runs._draw(res, name, tmp_path / "b.png")
    assert not (tmp_path / "b.png").exists()
    monkeypatch.undo()
    runs._draw(res, name, tmp_path / "c.png")
    assert next(iter(runs._figures.values())) is not before
