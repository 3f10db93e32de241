"""The paper's figures, drawn from run results (matplotlib, Agg backend).

* :func:`group_figure`: input ``u``, output ``y`` with ``y_ref``, tracking error ``e`` with
  the funnel ``±psi``, for a group of runs (the paper's per-experiment figures);
* :func:`funnel_overview`: the funnel radius ``psi(t)`` of each funnel parameter set;
* :func:`performance_scatter`: ``e_sum_t`` vs ``u_sum_t`` (transient) or ``e_sum_s`` vs
  ``sigma2_u_s`` (stationary), one marker per run, coloured by controller structure, log axes;
* :func:`sensitivity_figure`: which finding holds for which bench value;
* :func:`save_figure`: PNG and PDF of a figure.

Every function takes results (or values computed from them) and returns a
:class:`matplotlib.figure.Figure`; nothing here simulates.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.experiments.runs import figure_lock, forget_figure, reused_figure
from servofunnel.paper.findings import PAPER_RUNS, controller_type, exit_time
from servofunnel.sim.files import atomic_writer
from servofunnel.sim.results import Result, decimate

__all__ = [
    "CONTROLLER_COLOURS",
    "MAX_POINTS",
    "FigureJob",
    "draw_figures",
    "draw_job",
    "figure_jobs",
    "funnel_overview",
    "funnel_radius",
    "group_figure",
    "kinds_of",
    "performance_scatter",
    "save_figure",
    "sensitivity_figure",
]

CONTROLLER_COLOURS: dict[str, str] = {
    "feedforward": "tab:blue",
    "feedback": "tab:orange",
    "combined": "tab:green",
    "unknown": "tab:gray",
}
"""Marker colour per controller structure in the scatter plots."""

_ZERO_FLOOR_FACTOR = 1e-3

MAX_POINTS = 2000
"""Points per drawn signal: min-max decimation (:func:`~servofunnel.sim.results.decimate`)
to 1,000 bins, about one per pixel column of a time axis in the 110 dpi PNG (the axes are
about 7.4 in wide: 810 px), so every extreme stays visible. Drawing cost grows with the
points; 4,000 took 1.5x the time for no visible difference."""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _subplots(key: str, nrows: int, figsize: tuple[float, float], reuse: bool) -> tuple[Any, list]:
    """A figure of ``nrows`` stacked axes sharing x: new, or this process's reused one."""
    if reuse:
        fig = reused_figure(key, figsize, nrows)
        return fig, list(fig.axes)
    fig, axes = _plt().subplots(nrows, 1, sharex=True, squeeze=False, figsize=figsize)
    return fig, list(axes[:, 0])


def _first(res: Result, name: str) -> np.ndarray | None:
    if name not in res.names:
        return None
    return np.asarray(res[name], dtype=float).reshape(len(res), -1)[:, 0]


def _line(ax: Any, t: np.ndarray, x: np.ndarray, **kw: Any) -> None:
    ax.plot(*decimate(t, x, MAX_POINTS), **kw)


def _label(name: str, res: Result) -> str:
    t = exit_time(res) if "psi" in res.names else None
    return name if t is None else f"{name} (left at {t:.2f} s)"


def group_figure(results: Mapping[str, Result], title: str = "", *, reuse: bool = False) -> Any:
    """Input, output and tracking error of a group of runs, one colour per run.

    Parameters
    ----------
    results : mapping of str to Result
        The runs of the group, by name (drawn in this order).
    title : str
        Figure title.
    reuse : bool
        Draw on this process's reused figure (:func:`~servofunnel.experiments.runs.reused_figure`:
        the same pixels, less time) instead of a new one; it is emptied by the next call.

    Returns
    -------
    matplotlib.figure.Figure
        Three stacked panels sharing the time axis: ``u``; ``y`` (solid) with ``y_ref``
        (black, dashed, drawn once per distinct reference); ``e`` with ``±psi`` (dotted,
        in the run's colour) where the run has a funnel. A cross marks where a run left
        the funnel.

    Raises
    ------
    ValueError
        If ``results`` is empty.
    """
    if not results:
        raise ValueError("results: need at least one run to draw a group figure")
    plt = _plt()
    fig, (ax_u, ax_y, ax_e) = _subplots("group", 3, (8.5, 8.0), reuse)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    refs_drawn: list[np.ndarray] = []
    u_all: list[np.ndarray] = []
    for i, (name, res) in enumerate(results.items()):
        c = colours[i % len(colours)]
        t = res.t
        u, y, yref, e, psi = (_first(res, n) for n in ("u", "y", "y_ref", "e", "psi"))
        lab = _label(name, res)
        if u is not None:
            _line(ax_u, t, u, color=c, lw=0.7, label=lab)
            u_all.append(u)
        if y is not None:
            _line(ax_y, t, y, color=c, lw=0.8, label=name)
        if yref is not None and not any(
            r.shape == yref.shape and np.array_equal(r, yref) for r in refs_drawn
        ):
            if not any(
                r.size >= yref.size and np.array_equal(r[: yref.size], yref) for r in refs_drawn
            ):
                _line(
                    ax_y, t, yref, color="k", ls="--", lw=1.0, label=None if refs_drawn else "y_ref"
                )
                refs_drawn.append(yref)
        if e is not None:
            _line(ax_e, t, e, color=c, lw=0.7, label=name)
        if psi is not None:
            _line(ax_e, t, psi, color=c, ls=":", lw=1.0)
            _line(ax_e, t, -psi, color=c, ls=":", lw=1.0)
            t_out = exit_time(res)
            if t_out is not None and e is not None:
                k = min(int(np.searchsorted(t, t_out)), len(t) - 1)
                ax_e.plot([t[k]], [e[k]], marker="x", color=c, ms=9, mew=2)
    ax_u.set_ylabel("input u [-]")
    if u_all:
        # a run that left the funnel ends with an input spike; keep the axis on the rest
        cat = np.concatenate(u_all)
        cat = cat[np.isfinite(cat)]
        if cat.size:
            lo, hi = np.percentile(cat, [0.05, 99.95])
            pad = 0.15 * max(hi - lo, 1e-9)
            if cat.min() < lo - pad or cat.max() > hi + pad:
                ax_u.set_ylim(lo - pad, hi + pad)
                ax_u.set_title(
                    f"axis clipped; input range [{cat.min():.3g}, {cat.max():.3g}]",
                    fontsize="small",
                    loc="right",
                )
    ax_y.set_ylabel("output y")
    ax_e.set_ylabel("error e")
    ax_e.set_xlabel("t [s]")
    with_psi = [r for r in results.values() if "psi" in r.names and "e" in r.names and len(r)]
    if with_psi:
        psi_max = max(float(np.max(_first(r, "psi"))) for r in with_psi)
        psi_end = max(float(_first(r, "psi")[-1]) for r in with_psi)
        e_max = max(float(np.nanmax(np.abs(_first(r, "e")))) for r in with_psi)
        lim = min(1.15 * psi_max, max(1.5 * e_max, 1.3 * psi_end))
        if math.isfinite(lim) and lim > 0:
            ax_e.set_ylim(-lim, lim)
        ax_e.set_title("dotted: funnel ±psi", fontsize="small", loc="right")
    for ax in (ax_u, ax_y, ax_e):
        ax.grid(True, alpha=0.3)
    ax_u.legend(fontsize="x-small", loc="best")
    ax_y.legend(fontsize="x-small", loc="best")
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.93, bottom=0.07, hspace=0.18)
    return fig


def funnel_radius(res: Result) -> tuple[str, Any] | None:
    """The funnel of a run's resolved config as a callable ``psi(t)``, with a label.

    Parameters
    ----------
    res : Result
        A run with ``meta["config"]``.

    Returns
    -------
    (str, callable) or None
        ``("s=.., q=.., c=..", psi)``, or ``None`` if the run has no funnel feedback.
    """
    from servofunnel.core.feedback import ConstantFunnel, ExponentialFunnel

    cfg = res.meta.get("config") or {}
    fb = (cfg.get("controller") or {}).get("feedback")
    if not fb or "funnel" not in fb:
        return None
    f = fb["funnel"]
    if f.get("type") == "constant":
        return f"c={f['c']:g}", ConstantFunnel(f["c"])
    return f"s={f['s']:g}, q={f['q']:g}, c={f['c']:g}", ExponentialFunnel(f["s"], f["q"], f["c"])


def funnel_overview(
    funnels: Mapping[str, Result], duration: float | None = None, *, reuse: bool = False
) -> Any:
    """The funnel radius ``psi(t)`` of each parameter set (the paper's funnel overview).

    Parameters
    ----------
    funnels : mapping of str to Result
        Label (e.g. ``"P_fb1"``) -> a run using that funnel; ``psi`` is evaluated from the
        run's config over the whole run duration (also beyond an early exit).
    duration : float, optional
        Time span to draw; default the longest configured run duration.
    reuse : bool
        Draw on this process's reused figure (see :func:`group_figure`).

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ValueError
        If no run has a funnel.
    """
    items = [(lab, funnel_radius(r), r) for lab, r in funnels.items()]
    items = [(lab, f, r) for lab, f, r in items if f is not None]
    if not items:
        raise ValueError("funnels: none of the runs has a funnel feedback")
    if duration is None:
        duration = max(
            float((r.meta.get("config") or {}).get("duration", r.t[-1])) for _, _, r in items
        )
    t = np.linspace(0.0, duration, 1501)
    fig, (ax,) = _subplots("funnels", 1, (8.0, 4.2), reuse)
    for lab, (desc, fun), _ in items:
        ax.plot(t, np.asarray(fun(t), dtype=float), label=f"{lab}: {desc}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("funnel radius psi [rad/s]")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title("psi(t) = s exp(-q t) + c")
    fig.subplots_adjust(left=0.11, right=0.97, top=0.91, bottom=0.12)
    return fig


def performance_scatter(
    metrics: Mapping[str, Mapping[str, float]],
    kinds: Mapping[str, str],
    regime: str = "transient",
    beyond: Collection[str] = (),
    *,
    reuse: bool = False,
) -> Any:
    """The paper's performance plot: one marker per run, coloured by controller, log axes.

    Parameters
    ----------
    metrics : mapping of str to mapping
        Run name -> its metrics (``u_sum_t, e_sum_t, sigma2_u_s, e_sum_s``).
    kinds : mapping of str to str
        Run name -> controller structure (keys of :data:`CONTROLLER_COLOURS`).
    regime : {"transient", "stationary"}
        ``transient``: ``e_sum_t`` over ``u_sum_t``; ``stationary``: ``e_sum_s`` over
        ``sigma2_u_s``.
    beyond : collection of str
        Runs that are not the paper's, drawn as diamonds.
    reuse : bool
        Draw on this process's reused figure (see :func:`group_figure`).

    Returns
    -------
    matplotlib.figure.Figure

    Notes
    -----
    Log axes cannot show zero: a value below ``1e-3`` times the smallest value above
    machine precision of its axis (the feedforward-only input variance, zero up to
    rounding) is drawn at that floor with an open marker, and the legend says so.
    Non-finite values are left out and listed in the title.

    Raises
    ------
    ValueError
        On an unknown regime.
    """
    if regime not in ("transient", "stationary"):
        raise ValueError(f"regime: must be 'transient' or 'stationary', got {regime!r}")
    xk, yk = ("u_sum_t", "e_sum_t") if regime == "transient" else ("sigma2_u_s", "e_sum_s")
    names = list(metrics)
    x = np.array([metrics[n][xk] for n in names], dtype=float)
    y = np.array([metrics[n][yk] for n in names], dtype=float)
    finite = np.isfinite(x) & np.isfinite(y)

    def floor(v: np.ndarray) -> float:
        big = v[finite & (v > 1e-12 * max(np.max(np.abs(v[finite]), initial=0.0), 1e-300))]
        return float(np.min(big) * _ZERO_FLOOR_FACTOR) if big.size else 1e-12

    fx, fy = floor(x), floor(y)
    fig, (ax,) = _subplots("performance", 1, (7.5, 5.5), reuse)
    seen: set[str] = set()
    floored_any = False
    for i, n in enumerate(names):
        if not finite[i]:
            continue
        k = kinds.get(n, "unknown")
        xi, yi = x[i], y[i]
        floored = xi < fx or yi < fy
        floored_any = floored_any or floored
        xi, yi = max(xi, fx), max(yi, fy)
        ax.scatter(
            [xi],
            [yi],
            s=45,
            marker="D" if n in beyond else "o",
            edgecolors=CONTROLLER_COLOURS.get(k, "tab:gray"),
            facecolors="none" if floored else CONTROLLER_COLOURS.get(k, "tab:gray"),
            label=k if k not in seen else None,
            zorder=3,
        )
        seen.add(k)
        ax.annotate(n, (xi, yi), textcoords="offset points", xytext=(4, 3), fontsize=6.5)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel({"u_sum_t": "u_sum_t = ∫_0^10 u² dt", "sigma2_u_s": "sigma²_s(u), 10-15 s"}[xk])
    ax.set_ylabel({"e_sum_t": "e_sum_t = ∫_0^10 e² dt", "e_sum_s": "e_sum_s = ∫_10^15 e² dt"}[yk])
    ax.grid(True, which="both", alpha=0.3)
    if any(n in beyond for n in names):
        ax.scatter(
            [],
            [],
            s=45,
            marker="D",
            facecolors="0.6",
            edgecolors="0.6",
            label="beyond the paper (diamond)",
        )
    if floored_any:
        ax.scatter(
            [], [], s=45, facecolors="none", edgecolors="k", label="≈ 0, drawn at the axis floor"
        )
    ax.legend(fontsize="small")
    missing = [n for i, n in enumerate(names) if not finite[i]]
    title = f"{regime} regime"
    if missing:
        title += " (not finite: " + ", ".join(missing) + ")"
    ax.set_title(title, fontsize="medium")
    fig.subplots_adjust(left=0.12, right=0.97, top=0.93, bottom=0.11)
    return fig


def sensitivity_figure(
    rows: Sequence[tuple[str, Any, bool]],
    finding_ids: Sequence[str],
    verdicts: Sequence[Sequence[bool | None]],
) -> Any:
    """A grid: one row per (bench value, setting), one column per finding, holds / fails.

    Parameters
    ----------
    rows : sequence of (str, value, bool)
        ``(parameter, value, is_default)`` per row.
    finding_ids : sequence of str
        Column labels.
    verdicts : sequence of sequences
        ``verdicts[i][j]``: finding ``j`` holds (True), fails (False) or could not be
        evaluated (None) at row ``i``.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ValueError
        If the shapes of ``rows``, ``finding_ids`` and ``verdicts`` disagree.
    """
    if len(verdicts) != len(rows) or any(len(v) != len(finding_ids) for v in verdicts):
        raise ValueError(f"verdicts: must be {len(rows)} rows of {len(finding_ids)} entries")
    plt = _plt()
    from matplotlib.colors import ListedColormap

    grid = np.array(
        [[np.nan if v is None else float(v) for v in row] for row in verdicts], dtype=float
    )
    fig, ax = plt.subplots(figsize=(1.1 * len(finding_ids) + 3.2, 0.32 * len(rows) + 1.3))
    cmap = ListedColormap(["#e06666", "#6aa84f"])
    ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, vmin=0, vmax=1, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(finding_ids)):
            v = grid[i, j]
            ax.text(
                j,
                i,
                "?" if math.isnan(v) else ("holds" if v else "fails"),
                ha="center",
                va="center",
                fontsize=7,
                color="white",
            )
    labels = [
        f"{p} = {v:g}" + (" (default)" if d else "")
        if isinstance(v, (int, float))
        else f"{p} = {v}"
        for p, v, d in rows
    ]
    ax.set_yticks(range(len(rows)), labels, fontsize=7.5)
    for tick, (_, _, d) in zip(ax.get_yticklabels(), rows):
        if d:
            tick.set_fontweight("bold")
    ax.set_xticks(range(len(finding_ids)), finding_ids)
    ax.xaxis.tick_top()
    prev = None
    for i, (p, _, _) in enumerate(rows):
        if prev is not None and p != prev:
            ax.axhline(i - 0.5, color="k", lw=1.2)
        prev = p
    ax.set_title(
        "findings on the simulated bench, one bench value varied at a time",
        fontsize="medium",
        pad=22,
    )
    fig.tight_layout()
    return fig


_PNG_OPTIONS: dict[str, Any] = {"pil_kwargs": {"compress_level": 1}}
_PDF_RC: dict[str, Any] = {"pdf.compression": 1}
"""zlib level 1 for both files: 13 % larger PNGs, 10 % larger PDFs, and a quarter less
time for the reproduction's figures than the default level 6 (measured on its 14 figures)."""


def save_figure(fig: Any, stem: str | Path, dpi: int = 110) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf`` atomically and close the figure.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.
    stem : str or Path
        Path without suffix.
    dpi : int
        Resolution of the PNG.

    Returns
    -------
    list of Path
        The PNG and PDF paths.
    """
    plt = _plt()
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for fmt, kw in (("png", _PNG_OPTIONS), ("pdf", {})):
        path = stem.with_suffix(f".{fmt}")
        with atomic_writer(path) as fh, plt.rc_context(_PDF_RC):
            fig.savefig(fh, format=fmt, dpi=dpi, **kw)
        out.append(path)
    plt.close(fig)
    return out


def kinds_of(results: Mapping[str, Result]) -> dict[str, str]:
    """Run name -> controller structure (:func:`.findings.controller_type`).

    Parameters
    ----------
    results : mapping of str to Result
        Runs by name.
    """
    return {n: controller_type(r) for n, r in results.items()}


# -- the reproduction's figure set ------------------------------------------------------


def _funnel_label(name: str) -> str:
    m = re.search(r"_P(\d+)_", name)
    return f"P_fb{m.group(1)}" if m else name


FigureJob = tuple[str, Callable[..., Any], tuple[Any, ...]]
"""``(key, function, arguments)``: the figure ``function(*arguments)``, saved as ``key``."""


def figure_jobs(results: Mapping[str, Result]) -> list[FigureJob]:
    """The reproduction's figures, each as a job that can be drawn in any process.

    Parameters
    ----------
    results : mapping of str to Result
        Run name -> its result (the shipped experiments' names).

    Returns
    -------
    list of FigureJob
        ``(key, function, arguments)`` per figure: ``group_<g>`` per group,
        ``compare_1kHz``, ``funnel_overview``, ``performance_<regime>``. Each job carries
        only the runs it draws, and everything in it pickles (module-level functions).
    """
    jobs: list[FigureJob] = []
    groups: dict[str, dict[str, Result]] = {}
    for n, r in results.items():
        groups.setdefault(str(r.meta.get("group", "runs")), {})[n] = r
    order = ["feedforward", "feedback", "feedback_P6", "combined"]
    keys = sorted(groups, key=lambda g: (order.index(g) if g in order else len(order), g))
    for g in keys:
        members = groups[g]
        jobs.append((f"group_{g}", group_figure, (members, f"group {g}: " + ", ".join(members))))
    compare = [n for n in ("ffw_P5_1kHz", "fb_P6_1kHz", "combined_P6_1kHz") if n in results]
    if len(compare) == 3:
        title = "1 kHz: feedforward only, feedback only, combined"
        jobs.append(("compare_1kHz", group_figure, ({n: results[n] for n in compare}, title)))
    funnels: dict[str, Result] = {}
    seen = set()
    paper = [n for n in results if n in PAPER_RUNS]
    for n in sorted(paper, key=lambda n: (controller_type(results[n]) != "feedback", n)):
        f = funnel_radius(results[n])
        if f is None or f[0] in seen:
            continue
        seen.add(f[0])
        funnels[_funnel_label(n)] = results[n]
    if funnels:
        jobs.append(("funnel_overview", funnel_overview, (dict(sorted(funnels.items())),)))
    metrics = {n: r.metrics() for n, r in results.items()}
    kinds = kinds_of(results)
    beyond = [n for n in results if n not in PAPER_RUNS]
    for regime in ("transient", "stationary"):
        jobs.append(
            (f"performance_{regime}", performance_scatter, (metrics, kinds, regime, beyond))
        )
    return jobs


def draw_job(job: FigureJob, figdir: str | Path) -> Path:
    """Draw one figure job and save it (PNG and PDF) in ``figdir``.

    Parameters
    ----------
    job : FigureJob
        From :func:`figure_jobs`.
    figdir : str or Path
        Directory for the figure files (must exist).

    Returns
    -------
    Path
        The PNG file.

    Notes
    -----
    :func:`group_figure`, :func:`funnel_overview` and :func:`performance_scatter` are
    drawn on this process's reused figure of their kind (the same pixels as a new one).
    """
    key, fn, args = job
    if fn not in _REUSABLE:
        return save_figure(fn(*args), Path(figdir) / key)[0]
    with figure_lock:
        try:
            return save_figure(fn(*args, reuse=True), Path(figdir) / key)[0]
        except BaseException:
            forget_figure()  # one may be half drawn: none is reused
            raise


_REUSABLE = (group_figure, funnel_overview, performance_scatter)
"""Figure functions :func:`draw_job` draws on a reused figure (``reuse=True``)."""


def draw_figures(results: Mapping[str, Result], figdir: Path) -> dict[str, Path]:
    """Draw and save the reproduction's figures (PNG and PDF), here, one after another.

    Parameters
    ----------
    results : mapping of str to Result
        Run name -> its result (the shipped experiments' names).
    figdir : Path
        Directory for the figure files (must exist).

    Returns
    -------
    dict of str to Path
        Figure key (``group_<g>``, ``compare_1kHz``, ``funnel_overview``,
        ``performance_<regime>``) -> its PNG file.
    """
    return {job[0]: draw_job(job, figdir) for job in figure_jobs(results)}
