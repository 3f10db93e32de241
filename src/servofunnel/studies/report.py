"""Figures and a text summary of a study directory.

* **stability map** (``stability.png``): the first grid axis (the sampling rate if it is
  varied) across, the second one up, one panel per combination of the remaining grid
  axes; each cell shows the share of its runs (Monte-Carlo draws, noise seeds) that kept
  the error in the funnel, and, where runs left it, the median time they did;
* **metric heat maps** (``metric_<name>.png``): the median of each metric over the runs
  of a cell that held (a run that left the funnel ended early, its metrics cover a
  shorter window);
* **distributions** (``distributions.png``, Monte-Carlo studies): a histogram of each
  metric and each drawn parameter against the stationary error, coloured by outcome.

:func:`study_report` writes them into ``DIR/figures`` and returns the summary text
(also written to ``DIR/summary.md``).
"""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.sim.files import atomic_write_text, atomic_writer
from servofunnel.sim.metrics import PAPER_METRICS as METRICS
from servofunnel.studies.store import StudyStore

__all__ = ["axis_columns", "cell_table", "grid_figures", "study_report"]

_HELD = "ok"
_STATUS_COLOURS = {"ok": "tab:green", "left_funnel": "tab:red", "invalid": "tab:gray",
                   "error": "black", "diverged": "tab:purple", "newton_failed": "tab:orange",
                   "nonfinite": "tab:brown"}


def axis_columns(df: Any, manifest: dict[str, Any]) -> tuple[Any, list[tuple[str, list[Any]]]]:
    """One categorical column per grid axis, with its categories in plan order.

    Parameters
    ----------
    df : pandas.DataFrame
        The study results.
    manifest : dict
        The study manifest.

    Returns
    -------
    (pandas.DataFrame, list of (column, categories))
        The frame with added ``axis:<name>`` columns, and the axes.
    """
    df = df.copy()
    axes = []
    for ax in manifest["grid"]:
        col = f"axis:{ax['name']}"
        if ax["labels"]:
            df[col] = df[ax["name"]]
            present = set(df[col].unique())
            cats = [c for c in ax["labels"] if c in present]
        elif len(ax["paths"]) == 1:
            df[col] = df[ax["paths"][0]]
            vals = [v for v in df[col].unique() if v is not None]
            try:
                cats = sorted(vals)
            except TypeError:
                cats = vals
        else:
            names = [p.split(".")[-1] for p in ax["paths"]]
            df[col] = [", ".join(f"{n}={v}" for n, v in zip(names, vs, strict=True))
                       for vs in zip(*(df[p] for p in ax["paths"]), strict=True)]
            cats = list(dict.fromkeys(df[col]))
        axes.append((col, cats))
    return df, axes


def cell_table(df: Any, axes: list[tuple[str, list[Any]]]) -> Any:
    """Per grid cell: runs, share held, median time of leaving the funnel, median metrics.

    Parameters
    ----------
    df : pandas.DataFrame
        Results with ``axis:`` columns (see :func:`axis_columns`).
    axes : list of (column, categories)
        The grid axes.

    Returns
    -------
    pandas.DataFrame
        One row per cell: the axis columns, ``runs``, ``held`` (share of status ``ok``),
        ``failed`` (status ``error``/``invalid``), ``t_left_median`` and the medians of
        the metrics over the held runs.
    """
    import pandas as pd

    cols = [c for c, _ in axes]
    rows = []
    groups = df.groupby(cols, sort=False, dropna=False) if cols else [((), df)]
    for key, g in groups:
        key = key if isinstance(key, tuple) else (key,)
        held = g[g["status"] == _HELD]
        left = g["t_left_funnel"].dropna()
        row = dict(zip(cols, key, strict=True))
        row.update(runs=len(g), held=len(held) / len(g),
                   failed=int(g["status"].isin(["error", "invalid"]).sum()),
                   t_left_median=float(left.median()) if len(left) else math.nan)
        for m in METRICS:
            row[m] = float(held[m].median()) if len(held) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def _fmt(v: Any, digits: int = 4) -> str:
    """A value for a label or table: integral numbers in full (``1000``, ``20000``, not
    ``1e+03``), others with ``digits`` significant digits (no exponent below 1e15)."""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        x = float(v)
        if math.isfinite(x) and x.is_integer() and abs(x) < 1e15:
            return str(int(x))
        if math.isfinite(x) and 10.0**digits <= abs(x) < 1e15:  # 1543.2 -> 1540, not 1.54e+03
            return str(int(round(x, digits - 1 - math.floor(math.log10(abs(x))))))
        return f"{x:.{digits}g}"
    return str(v)


def _grid_layout(axes: list[tuple[str, list[Any]]]):
    if not axes:
        return None, None, []
    x = axes[0]
    for i, (c, _) in enumerate(axes):
        if c == "axis:rate":
            x = axes[i]
    rest = [a for a in axes if a is not x]
    funnel = [a for a in rest if "funnel" in a[0]]
    y = funnel[0] if funnel else (max(rest, key=lambda a: len(a[1])) if rest else None)
    facets = [a for a in rest if a is not y]
    return x, y, facets


def _heat(ax: Any, grid: np.ndarray, text: list[list[str]], x: Any, y: Any, cmap: str,
          vmin: float | None, vmax: float | None) -> Any:
    im = ax.imshow(grid, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_xticks(range(len(x[1])), [_fmt(v) for v in x[1]], rotation=45, fontsize=7)
    ax.set_xlabel(x[0].removeprefix("axis:"))
    if y is not None:
        ax.set_yticks(range(len(y[1])), [_fmt(v) for v in y[1]], fontsize=7)
        ax.set_ylabel(y[0].removeprefix("axis:"))
    else:
        ax.set_yticks([])
    for i, row in enumerate(text):
        for j, s in enumerate(row):
            if s:
                ax.text(j, i, s, ha="center", va="center", fontsize=6)
    return im


def _panels(cells: Any, x: Any, y: Any, facets: list, value: str, fmt_cell) -> list:
    combos = list(itertools.product(*[f[1] for f in facets])) if facets else [()]
    out = []
    for combo in combos:
        sub = cells
        for (col, _), v in zip(facets, combo, strict=True):
            sub = sub[sub[col] == v]
        ny = len(y[1]) if y is not None else 1
        grid = np.full((ny, len(x[1])), np.nan)
        text = [["" for _ in x[1]] for _ in range(ny)]
        for _, r in sub.iterrows():
            j = x[1].index(r[x[0]]) if r[x[0]] in x[1] else None
            i = y[1].index(r[y[0]]) if y is not None and r[y[0]] in y[1] else 0
            if j is None:
                continue
            grid[i, j] = r[value]
            text[i][j] = fmt_cell(r)
        parts = [f"{c.removeprefix('axis:')}={_fmt(v)}"
                 for (c, _), v in zip(facets, combo, strict=True)]
        title = ("\n" if sum(map(len, parts)) > 40 else ", ").join(parts)
        out.append((title, grid, text))
    return out


def _figure(panels: list, x: Any, y: Any, cmap: str, label: str, suptitle: str,
            vmin: float | None, vmax: float | None, ncol: int = 3) -> Any:
    """Heat-map panels on one colour scale with one colour bar.

    With ``vmin``/``vmax`` None the scale spans the finite values of every panel (so
    the one bar is true for each of them). Axis labels only on the outer panels, long
    panel titles on two lines, constrained layout: no label overlaps another.
    """
    import matplotlib.pyplot as plt

    finite = [g[np.isfinite(g)] for _, g, _ in panels]
    finite = np.concatenate(finite) if finite else np.array([])
    if vmin is None and finite.size:
        vmin = float(finite.min())
    if vmax is None and finite.size:
        vmax = float(finite.max())
    if vmin is not None and vmax is not None and vmax <= vmin:
        vmin, vmax = vmin - 0.5, vmax + 0.5
    n = len(panels)
    ncol = max(1, min(n, ncol))
    nrow = math.ceil(n / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.6 * ncol + 1.2, 3.6 * nrow + 0.8),
                            squeeze=False, layout="constrained")
    im = None
    for k, (title, grid, text) in enumerate(panels):
        ax = axs[k // ncol][k % ncol]
        im = _heat(ax, grid, text, x, y, cmap, vmin, vmax)
        ax.set_title(title, fontsize=8)
        if k % ncol:
            ax.set_ylabel("")
        if k + ncol < n:  # a panel below carries the x label
            ax.set_xlabel("")
    for k in range(n, nrow * ncol):
        axs[k // ncol][k % ncol].axis("off")
    if im is not None:
        fig.colorbar(im, ax=axs, shrink=0.8, label=label)
    fig.suptitle(suptitle, fontsize=10)
    return fig


def _save(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_writer(path, "wb") as fh:
        fig.savefig(fh, dpi=110, format="png")
    plt.close(fig)


def _stability_cell(r: Any) -> str:
    if r["failed"] == r["runs"]:
        return "fail"
    if r["held"] >= 1.0:
        return "held"
    s = f"{r['held']:.0%}" if r["held"] > 0 else ""
    if math.isfinite(r["t_left_median"]):
        s = (s + "\n" if s else "") + f"{r['t_left_median']:.1f}s"
    return s


def _distributions(df: Any, manifest: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    drawn = [d["path"] for d in manifest["random"]]
    ncol = max(len(METRICS), len(drawn))
    fig, axs = plt.subplots(2, ncol, figsize=(3.4 * ncol, 6.2), squeeze=False,
                            layout="constrained")
    held = df[df["status"] == _HELD]
    for j, m in enumerate(METRICS):
        ax = axs[0][j]
        v = held[m].to_numpy(float)
        v = v[np.isfinite(v)]
        if len(v):
            counts, edges = np.histogram(v, bins=min(40, max(5, len(v) // 5)))
            ax.stairs(counts, edges, fill=True, color="tab:blue")  # one artist, not 40 bars
        ax.set_title(f"{m} (held runs: {len(held)}/{len(df)})", fontsize=8)
    for j in range(len(METRICS), ncol):
        axs[0][j].axis("off")
    for j, p in enumerate(drawn):
        ax = axs[1][j]
        for status, g in df.groupby("status"):
            # markers of one line per status: as fast as a scatter of 100k points gets
            # (pixel markers beyond 20k points: every point drawn, at a fraction of the cost)
            ax.plot(g[p].to_numpy(float), g["e_sum_s"].to_numpy(float),
                    "," if len(g) > 20000 else ".", ms=2.5, alpha=0.6, rasterized=True,
                    color=_STATUS_COLOURS.get(status, "tab:gray"), label=f"{status} ({len(g)})")
        ax.set_xlabel(p, fontsize=8)
        ax.set_ylabel("e_sum_s", fontsize=8)
        ax.set_yscale("log")
        ax.legend(fontsize=6)
    for j in range(len(drawn), ncol):
        axs[1][j].axis("off")
    fig.suptitle(f"{manifest['name']}: Monte-Carlo distributions", fontsize=10)
    _save(fig, path)


def grid_figures(cells: Any, axes: list[tuple[str, list[Any]]], name: str):
    """The stability map and the metric heat maps of a study's cells.

    Parameters
    ----------
    cells : pandas.DataFrame
        From :func:`cell_table`.
    axes : list of (column, categories)
        From :func:`axis_columns` (at least one).
    name : str
        The study name (figure titles).

    Yields
    ------
    (str, matplotlib.figure.Figure)
        File name and figure, one at a time (the caller saves and closes each).
    """
    x, y, facets = _grid_layout(axes)
    ncol = len(facets[-1][1]) if facets and len(facets[-1][1]) <= 4 else 3
    panels = _panels(cells, x, y, facets, "held", _stability_cell)
    yield "stability.png", _figure(
        panels, x, y, "RdYlGn", "share of runs that stayed in the funnel",
        f"{name}: stability map (cell text: median time of leaving the funnel)", 0.0, 1.0, ncol)
    for m in METRICS:
        cells_m = cells.assign(**{f"log_{m}": np.log10(cells[m].where(cells[m] > 0))})
        panels = _panels(cells_m, x, y, facets, f"log_{m}",
                         lambda r, m=m: f"{r[m]:.2g}" if math.isfinite(r[m]) else "")
        yield f"metric_{m}.png", _figure(panels, x, y, "viridis",
                                         f"log10 median {m} (held runs)", f"{name}: {m}",
                                         None, None, ncol)


def study_report(directory: str | os.PathLike[str]) -> str:
    """Draw a study's figures into ``DIR/figures`` and summarise it.

    Parameters
    ----------
    directory : str or os.PathLike
        A study directory written by :func:`~servofunnel.studies.execute.run_study`.

    Returns
    -------
    str
        The summary (Markdown): runs done and missing, outcomes, and the per-cell table
        of the stability map. Also written to ``DIR/summary.md``.

    Raises
    ------
    UserError
        If ``directory`` is not a study directory.
    """
    import matplotlib

    matplotlib.use("Agg")
    store = StudyStore(directory)
    man = store.manifest()
    df = store.read()
    figdir = Path(directory) / "figures"
    figdir.mkdir(exist_ok=True)
    total = len(man["run_ids"])
    lines = [f"# Study {man['name']}", ""]
    if man.get("description"):
        lines += [man["description"], ""]
    lines.append(f"runs: {len(df)} of {total} done" + ("" if len(df) == total else
                                                      f" ({total - len(df)} missing)"))
    for path, reason in store.damaged:
        lines.append(f"damaged: {path} is unreadable ({reason}); its runs count as missing, "
                     "`servofunnel study` computes them again")
    counts = df["status"].value_counts().to_dict() if len(df) else {}
    lines.append("outcomes: " + (", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
                                 or "none"))
    if len(df):
        lines.append(f"compute time: {df['wall_time'].sum():.1f} s "
                     f"({df['wall_time'].mean() * 1e3:.0f} ms per run)")
    lines.append("")
    if not len(df):
        text = "\n".join(lines) + "\n"
        atomic_write_text(Path(directory) / "summary.md", text)
        return text
    dfa, axes = axis_columns(df, man)
    figures = []
    if axes:
        cells = cell_table(dfa, axes)
        for name, fig in grid_figures(cells, axes, man["name"]):
            _save(fig, figdir / name)
            figures.append(name)
        show = cells.rename(columns={c: c.removeprefix("axis:") for c, _ in axes})
        lines.append("| " + " | ".join(show.columns) + " |")
        lines.append("|" + "---|" * len(show.columns))
        for _, r in show.iterrows():
            lines.append("| " + " | ".join(_fmt(v, 3) for v in r) + " |")
        lines.append("")
    if man["random"]:
        _distributions(df, man, figdir / "distributions.png")
        figures.append("distributions.png")
    lines.append("figures: " + ", ".join(f"figures/{f}" for f in figures))
    text = "\n".join(lines) + "\n"
    atomic_write_text(Path(directory) / "summary.md", text)
    return text
