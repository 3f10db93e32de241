"""``servofunnel reproduce``: every run of the paper on the simulated bench, and the report.

:func:`reproduce` runs the shipped experiment files (SPEC section 7) in a process pool,
writes each run directory, draws the paper's figures from the runs, evaluates the paper's
findings (:mod:`servofunnel.paper.findings`) and its qualitative table, runs a one-at-a-time
sensitivity study over the bench values the paper does not give, and writes
``metrics.csv``, ``comparison.md``, ``sensitivity.csv`` and one self-contained
``report.html``. Layout of ``out``::

    runs/<name>/            one directory per run (timeseries.parquet, run.json, figure.png)
    figures/*.png, *.pdf    group figures, funnel overview, performance plots, sensitivity
    metrics.csv             one row per run
    comparison.md           the paper's table rebuilt from the runs, and the findings
    sensitivity.csv         finding verdicts per varied bench value
    report.html             everything above on one page (figures embedded)
"""

from __future__ import annotations

import csv
import math
import multiprocessing as mp
import os
import re
import sys
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from servofunnel.errors import UserError
from servofunnel.paper.findings import (
    PAPER_RUNS,
    Cell,
    Finding,
    compare_table,
    controller_type,
    evaluate_findings,
    exit_time,
)
from servofunnel.sim.metrics import PAPER_METRICS
from servofunnel.sim.results import Result

__all__ = [
    "METRIC_KEYS",
    "SENSITIVITY_GRID",
    "SENSITIVITY_RATIONALE",
    "Progress",
    "ReproduceSummary",
    "RunRow",
    "SensitivityStudy",
    "reproduce",
]

METRIC_KEYS = PAPER_METRICS
"""The paper's four metrics, in the order of ``metrics.csv``."""

SENSITIVITY_GRID: dict[str, tuple[float, ...]] = {
    "counts_per_rev": (2500.0, 5000.0, 10000.0, 20000.0, 40000.0),
    "cutoff_hz": (25.0, 50.0, 100.0, 200.0, 400.0),
    "delay": (0, 1, 3),
    "Fc": (0.0, 1.0, 2.0, 3.0, 4.0),
    "noise_std": (0.0, 0.01, 0.03, 0.1),
}
"""Bench values varied one at a time (each range contains the documented default)."""

SENSITIVITY_RATIONALE: dict[str, str] = {
    "counts_per_rev": "encoder resolution, factor 2 steps from a 625-line to a 10000-line "
    "encoder (4x quadrature); sets the velocity quantisation 2 pi / (counts dt)",
    "cutoff_hz": "velocity low-pass cutoff from 7x above the 3.6 Hz torsional mode to just "
    "below the 1 kHz loop's Nyquist frequency",
    "delay": "transport delay in whole samples: none (ideal), the default computation delay, and "
    "a slow I/O path of three samples",
    "Fc": "Coulomb friction level on the driven flywheel, 0 to twice the value inferred from "
    "P_ffw5",
    "noise_std": "white noise on the velocity estimate, from none to 10x the sampling-jitter "
    "estimate",
}
"""Why each range of :data:`SENSITIVITY_GRID` was chosen."""

_KEEP_SIGNALS: tuple[str, ...] = ("y", "y_ref", "e", "psi", "u")
"""Signals returned from the workers: what the figures and findings read."""


# -- progress bar --------------------------------------------------------------------------


class Progress:
    """A minimal progress bar on a text stream (thread safe).

    Parameters
    ----------
    total : int
        Number of steps, ``>= 0``.
    label : str
        Text in front of the bar.
    stream : text stream, optional
        Where to draw (default ``sys.stderr``). On a terminal the bar is redrawn in place;
        otherwise a line is written at 0, 25, 50, 75 and 100 %.
    enabled : bool
        ``False`` draws nothing.
    """

    def __init__(self, total: int, label: str, stream: TextIO | None = None, enabled: bool = True):
        if total < 0:
            raise ValueError(f"total: must be >= 0, got {total}")
        self.total, self.label, self.n = int(total), label, 0
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.perf_counter()
        self._last = -1.0
        self._quarter = -1
        self._lock = threading.Lock()
        self._draw(force=True)

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        frac = self.n / self.total if self.total else 1.0
        text = (
            f"{self.label} [{'#' * int(28 * frac):<28s}] {self.n}/{self.total} "
            f"{now - self._t0:5.1f} s"
        )
        if self.tty:
            if force or now - self._last >= 0.1 or self.n == self.total:
                self.stream.write("\r" + text)
                self.stream.flush()
                self._last = now
        else:
            q = int(4 * frac)
            if q != self._quarter:
                self.stream.write(text + "\n")
                self.stream.flush()
                self._quarter = q

    def update(self, n: int = 1) -> None:
        """Advance by ``n`` steps.

        Parameters
        ----------
        n : int
            Steps done since the last update.
        """
        with self._lock:
            self.n = min(self.total, self.n + n)
            self._draw()

    def close(self) -> None:
        """Finish the bar (a newline on a terminal)."""
        with self._lock:
            self.n = self.total
            self._draw(force=True)
            if self.enabled and self.tty:
                self.stream.write("\n")
                self.stream.flush()


# -- data ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunRow:
    """One row of ``metrics.csv``.

    Attributes
    ----------
    name, group, controller : str
        Experiment name, its group, ``feedforward``/``feedback``/``combined``.
    rate : float
        Control rate in Hz.
    status : str
        The run's status.
    metrics : dict
        The four metrics (:data:`METRIC_KEYS`).
    t_left_funnel : float or None
        When the error left the funnel, if it did.
    paper : bool
        Whether the run is one of the paper's (:data:`.findings.PAPER_RUNS`).
    wall : float
        Wall time of the run in its worker (simulation, files and per-run figure), s.
    """

    name: str
    group: str
    controller: str
    rate: float
    status: str
    metrics: dict[str, float]
    t_left_funnel: float | None
    paper: bool
    wall: float


@dataclass
class SensitivityStudy:
    """Finding verdicts with one bench value varied at a time.

    Attributes
    ----------
    rows : list of (str, value, bool)
        ``(parameter, value, is_default)`` per setting, grouped by parameter.
    finding_ids : list of str
        ``F1`` ... ``F6``.
    verdicts : list of list of bool
        ``verdicts[i][j]``: finding ``j`` holds at setting ``i``.
    evidence : list of list of str
        The evidence text behind each verdict.
    n_runs : int
        Simulations run for the study (the default settings reuse the main runs).
    wall : float
        Wall time of the study's simulations, s.
    """

    rows: list[tuple[str, Any, bool]] = field(default_factory=list)
    finding_ids: list[str] = field(default_factory=list)
    verdicts: list[list[bool]] = field(default_factory=list)
    evidence: list[list[str]] = field(default_factory=list)
    n_runs: int = 0
    wall: float = 0.0

    def holds_at(self, finding_id: str) -> list[tuple[str, Any]]:
        """The settings ``(parameter, value)`` at which ``finding_id`` holds.

        Parameters
        ----------
        finding_id : str
            ``"F1"`` ... ``"F6"``.
        """
        j = self.finding_ids.index(finding_id)
        return [(p, v) for (p, v, _), row in zip(self.rows, self.verdicts) if row[j]]


@dataclass
class ReproduceSummary:
    """What :func:`reproduce` did.

    Attributes
    ----------
    out : Path
        Output directory.
    runs : list of RunRow
        One per experiment, in name order.
    findings : list of Finding
        F1 ... F6 on the main runs.
    cells : list of Cell
        The paper's table rebuilt from the runs.
    sensitivity : SensitivityStudy or None
        The study, if it was run.
    wall_main : float
        Wall time of the main runs (simulation, run files, per-run figures), s.
    sim_main : float
        Sum over the main runs of their wall time in the workers, s.
    wall_total : float
        Wall time of the whole call, s.
    jobs : int
        Worker processes used (1: in-process).
    files : list of Path
        Files written (besides the run directories).
    """

    out: Path
    runs: list[RunRow]
    findings: list[Finding]
    cells: list[Cell]
    sensitivity: SensitivityStudy | None
    wall_main: float
    sim_main: float
    wall_total: float
    jobs: int
    files: list[Path] = field(default_factory=list)


# -- workers -------------------------------------------------------------------------------


def _strip(res: Result) -> Result:
    return Result(
        res.t,
        {n: res[n] for n in _KEEP_SIGNALS if n in res.names},
        status=res.status,
        events=res.events,
        meta=res.meta,
    )


def _work(task: tuple[str, tuple[str, ...], str | None]) -> tuple[Result, float]:
    """Run one experiment (module level, so a worker process can import it)."""
    from servofunnel.experiments.build import (
        experiment_path,
        load_experiment,
        run_experiment,
        simulate_experiment,
    )

    name, overrides, out_dir = task
    t0 = time.perf_counter()
    exp = load_experiment(experiment_path(name), list(overrides))
    res = run_experiment(exp, out_dir) if out_dir else simulate_experiment(exp)
    return _strip(res), time.perf_counter() - t0


class _Pool:
    """A process pool over ``jobs`` workers, or in-process execution for ``jobs == 1``."""

    def __init__(self, jobs: int):
        self.jobs = jobs
        self._ex: ProcessPoolExecutor | None = None
        if jobs > 1:
            methods = mp.get_all_start_methods()
            ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
            if ctx.get_start_method() == "forkserver":
                ctx.set_forkserver_preload(["servofunnel.experiments.build"])
            self._ex = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx)

    def submit(self, task: tuple[str, tuple[str, ...], str | None]) -> Future:
        if self._ex is not None:
            return self._ex.submit(_work, task)
        fut: Future = Future()
        try:
            fut.set_result(_work(task))
        except BaseException as exc:  # handed to the caller through the future
            fut.set_exception(exc)
        return fut

    def shutdown(self) -> None:
        if self._ex is not None:
            self._ex.shutdown(wait=True, cancel_futures=True)


def _resolve_jobs(jobs: int) -> int:
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 0:
        raise UserError(f"jobs: must be an integer >= 0 (0: all cores), got {jobs!r}")
    if jobs == 0:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # pragma: no cover - not Linux
            return max(1, os.cpu_count() or 1)
    return jobs


def _gather(
    futures: Sequence[Future], what: Sequence[str], progress: Progress
) -> list[tuple[Result, float]]:
    out = []
    for fut, label in zip(futures, what):
        try:
            out.append(fut.result())
        except Exception as exc:
            raise RuntimeError(f"run {label} failed: {type(exc).__name__}: {exc}") from exc
    progress.close()
    return out


def _with_progress(futures: Iterable[Future], progress: Progress) -> None:
    for fut in futures:
        fut.add_done_callback(lambda _f: progress.update())


# -- outputs -------------------------------------------------------------------------------


def _row(name: str, res: Result, wall: float) -> RunRow:
    m = res.metrics()
    rate = float(res.meta.get("rate", (res.meta.get("config") or {}).get("rate", math.nan)))
    return RunRow(
        name=name,
        group=str(res.meta.get("group", "")),
        controller=controller_type(res),
        rate=rate,
        status=res.status,
        metrics={k: float(m[k]) for k in METRIC_KEYS},
        t_left_funnel=exit_time(res) if "psi" in res.names else None,
        paper=name in PAPER_RUNS,
        wall=wall,
    )


def _fnum(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else "nan"


def write_metrics_csv(rows: Sequence[RunRow], path: Path) -> Path:
    """Write ``metrics.csv`` (floats with round-trip precision; NaN as ``nan``).

    Parameters
    ----------
    rows : sequence of RunRow
        The runs.
    path : Path
        Target file (written atomically).

    Returns
    -------
    Path
    """
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(
            [
                "name",
                "group",
                "controller",
                "rate",
                "status",
                *METRIC_KEYS,
                "t_left_funnel",
                "paper",
            ]
        )
        for r in rows:
            w.writerow(
                [
                    r.name,
                    r.group,
                    r.controller,
                    _fnum(r.rate),
                    r.status,
                    *(_fnum(r.metrics[k]) for k in METRIC_KEYS),
                    "" if r.t_left_funnel is None else _fnum(r.t_left_funnel),
                    int(r.paper),
                ]
            )
    tmp.replace(path)
    return path


def _write_text(path: Path, text: str) -> Path:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path


def write_sensitivity_csv(study: SensitivityStudy, path: Path) -> Path:
    """Write the study's verdicts: one row per setting, one column per finding."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["parameter", "value", "default", *study.finding_ids])
        for (p, v, d), row in zip(study.rows, study.verdicts):
            w.writerow([p, v, int(d), *("holds" if x else "fails" for x in row)])
    tmp.replace(path)
    return path


def _funnel_label(name: str) -> str:
    m = re.search(r"_P(\d+)_", name)
    return f"P_fb{m.group(1)}" if m else name


def _figures(results: Mapping[str, Result], figdir: Path) -> dict[str, Path]:
    """Draw and save the paper's figures; returns figure key -> PNG path."""
    from servofunnel.paper import figures as plots

    pngs: dict[str, Path] = {}
    groups: dict[str, dict[str, Result]] = {}
    for n, r in results.items():
        groups.setdefault(str(r.meta.get("group", "runs")), {})[n] = r
    order = ["feedforward", "feedback", "feedback_P6", "combined"]
    keys = sorted(groups, key=lambda g: (order.index(g) if g in order else len(order), g))
    for g in keys:
        members = groups[g]
        fig = plots.group_figure(members, title=f"group {g}: " + ", ".join(members))
        pngs[f"group_{g}"] = plots.save_figure(fig, figdir / f"group_{g}")[0]
    compare = [n for n in ("ffw_P5_1kHz", "fb_P6_1kHz", "combined_P6_1kHz") if n in results]
    if len(compare) == 3:
        fig = plots.group_figure(
            {n: results[n] for n in compare},
            title="1 kHz: feedforward only, feedback only, combined",
        )
        pngs["compare_1kHz"] = plots.save_figure(fig, figdir / "compare_1kHz")[0]
    funnels: dict[str, Result] = {}
    seen = set()
    paper = [n for n in results if n in PAPER_RUNS]
    for n in sorted(paper, key=lambda n: (controller_type(results[n]) != "feedback", n)):
        f = plots.funnel_radius(results[n])
        if f is None or f[0] in seen:
            continue
        seen.add(f[0])
        funnels[_funnel_label(n)] = results[n]
    if funnels:
        fig = plots.funnel_overview(dict(sorted(funnels.items())))
        pngs["funnel_overview"] = plots.save_figure(fig, figdir / "funnel_overview")[0]
    metrics = {n: r.metrics() for n, r in results.items()}
    kinds = plots.kinds_of(results)
    for regime in ("transient", "stationary"):
        beyond = [n for n in results if n not in PAPER_RUNS]
        fig = plots.performance_scatter(metrics, kinds, regime, beyond=beyond)
        pngs[f"performance_{regime}"] = plots.save_figure(fig, figdir / f"performance_{regime}")[0]
    return pngs


# -- sensitivity ---------------------------------------------------------------------------


def _settings(grid: Mapping[str, Sequence[Any]]) -> list[tuple[str, Any, bool]]:
    from servofunnel.sim.bench.presets import TORSIONAL_DEFAULTS

    rows = []
    for p, values in grid.items():
        if p not in TORSIONAL_DEFAULTS:
            raise UserError(
                f"sensitivity grid: unknown bench value {p!r} "
                f"(known: {', '.join(TORSIONAL_DEFAULTS)})"
            )
        default = TORSIONAL_DEFAULTS[p][0]
        vals = list(values)
        if not any(v == default for v in vals):
            vals.append(default)
        for v in sorted(vals):
            rows.append((p, v, v == default))
    return rows


def _bench_table(used: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Value, unit and source of each bench value a run used.

    The run's own description marks every value passed by the experiment builder as an
    override; the unit and the documented source come from
    :data:`~servofunnel.sim.bench.presets.TORSIONAL_DEFAULTS` wherever the value is the default.
    """
    from servofunnel.sim.bench.presets import TORSIONAL_DEFAULTS

    table = {}
    for k, d in used.items():
        value = d.get("value")
        default = TORSIONAL_DEFAULTS.get(k)
        if default is not None and value == default[0]:
            source = default[2]
        elif default is not None and k == "Fs" and value == used.get("Fc", {}).get("value"):
            source = f"follows Fc ({default[2]})"
        else:
            source = (
                f"set by the experiment file (default {default[0]!r})"
                if default
                else d.get("source", "")
            )
        table[k] = {
            "value": value,
            "unit": d.get("unit", default[1] if default else ""),
            "source": source,
        }
    return table


def _literal(v: Any) -> str:
    return str(int(v)) if isinstance(v, int) and not isinstance(v, bool) else repr(float(v))


# -- the main job --------------------------------------------------------------------------


def reproduce(
    out: str | os.PathLike[str],
    jobs: int = 0,
    sensitivity: bool = True,
    *,
    experiments: Sequence[str] | None = None,
    sensitivity_grid: Mapping[str, Sequence[Any]] | None = None,
    progress: bool = True,
    stream: TextIO | None = None,
) -> ReproduceSummary:
    """Run every shipped experiment, draw the figures, evaluate the findings, write the report.

    Parameters
    ----------
    out : path
        Output directory (created; existing files of the same names are replaced).
    jobs : int
        Worker processes; 0 uses every available core, 1 runs in this process.
    sensitivity : bool
        Run the sensitivity study (:data:`SENSITIVITY_GRID` unless ``sensitivity_grid``).
    experiments : sequence of str, optional
        Shipped experiment names to run (default: all). The findings and the table need
        all of them; with a subset they are skipped.
    sensitivity_grid : mapping, optional
        Bench value -> values to try, instead of :data:`SENSITIVITY_GRID`.
    progress : bool
        Draw progress bars on stderr.
    stream : text stream, optional
        Where the summary is printed (default ``sys.stdout``).

    Returns
    -------
    ReproduceSummary

    Raises
    ------
    UserError
        On a bad ``jobs`` value, an unknown experiment or bench value.
    RuntimeError
        If a simulation raised (naming the run and its overrides).
    """
    from servofunnel.experiments.build import list_experiments
    from servofunnel.paper.findings import FINDINGS
    from servofunnel.paper.report import comparison_markdown, render_report, summary_text

    t_start = time.perf_counter()
    stream = sys.stdout if stream is None else stream
    jobs = _resolve_jobs(jobs)
    shipped = [n for n, _ in list_experiments()]
    names = list(shipped if experiments is None else experiments)
    unknown = [n for n in names if n not in shipped]
    if unknown:
        raise UserError(f"experiments: unknown {', '.join(unknown)} (known: {', '.join(shipped)})")
    out = Path(out)
    figdir = out / "figures"
    (out / "runs").mkdir(parents=True, exist_ok=True)
    figdir.mkdir(parents=True, exist_ok=True)
    settings = (
        _settings(SENSITIVITY_GRID if sensitivity_grid is None else sensitivity_grid)
        if sensitivity
        else []
    )
    complete = set(PAPER_RUNS) <= set(names)
    sens_names = [n for n in names if n in PAPER_RUNS]  # what the findings are evaluated on

    pool = _Pool(min(jobs, max(1, len(names) * max(1, len(settings)))))
    try:
        # main runs
        t0 = time.perf_counter()
        bar = Progress(len(names), "runs       ", enabled=progress)
        futs = [pool.submit((n, (), str(out / "runs" / n))) for n in names]
        _with_progress(futs, bar)
        done = _gather(futs, names, bar)
        wall_main = time.perf_counter() - t0
        results = {n: r for n, (r, _) in zip(names, done)}
        rows = [_row(n, r, w) for n, (r, w) in zip(names, done)]

        # sensitivity runs go to the workers while this process draws the figures
        todo = [(p, v) for p, v, d in settings if not d]
        t_sens = time.perf_counter()
        sbar = None
        sfuts: list[list[Future]] = []
        if todo and complete:
            sbar = Progress(len(todo) * len(sens_names), "sensitivity", enabled=progress)
            for p, v in todo:
                fs = [pool.submit((n, (f"bench.{p}={_literal(v)}",), None)) for n in sens_names]
                _with_progress(fs, sbar)
                sfuts.append(fs)
        pngs = _figures(results, figdir)
        findings = evaluate_findings(results) if complete else []
        cells = compare_table(results) if complete else []

        study = None
        if settings and complete:
            study = SensitivityStudy(finding_ids=[f"F{i + 1}" for i in range(len(FINDINGS))])
            by_setting: dict[tuple[str, Any], list[Finding]] = {}
            for (p, v), fs in zip(todo, sfuts):
                labels = [f"{n} with bench.{p}={v}" for n in sens_names]
                got = []
                for fut, label in zip(fs, labels):
                    try:
                        got.append(fut.result()[0])
                    except Exception as exc:
                        raise RuntimeError(
                            f"run {label} failed: {type(exc).__name__}: {exc}"
                        ) from exc
                by_setting[(p, v)] = evaluate_findings(dict(zip(sens_names, got)))
                fs.clear()  # free the results of this setting
            if sbar is not None:
                sbar.close()
            study.wall = time.perf_counter() - t_sens
            study.n_runs = len(todo) * len(sens_names)
            for p, v, d in settings:
                fl = findings if d else by_setting[(p, v)]
                study.rows.append((p, v, d))
                study.verdicts.append([f.holds for f in fl])
                study.evidence.append([f.evidence for f in fl])
            from servofunnel.paper import figures as plots

            fig = plots.sensitivity_figure(study.rows, study.finding_ids, study.verdicts)
            pngs["sensitivity"] = plots.save_figure(fig, figdir / "sensitivity")[0]
    finally:
        pool.shutdown()

    files = [write_metrics_csv(rows, out / "metrics.csv")]
    files += sorted(figdir.glob("*.png")) + sorted(figdir.glob("*.pdf"))
    if complete:
        files.append(_write_text(out / "comparison.md", comparison_markdown(cells, findings, rows)))
    if study is not None:
        files.append(write_sensitivity_csv(study, out / "sensitivity.csv"))
    summary = ReproduceSummary(
        out=out,
        runs=rows,
        findings=findings,
        cells=cells,
        sensitivity=study,
        wall_main=wall_main,
        sim_main=sum(r.wall for r in rows),
        wall_total=0.0,
        jobs=pool.jobs,
    )
    # the bench table shows the bench of the paper's runs (all use the documented defaults)
    ref = next((r for n, r in results.items() if n in PAPER_RUNS), None)
    ref = ref if ref is not None else next(iter(results.values()), None)
    used = dict(ref.meta.get("bench", {})) if ref is not None else {}
    other = [n for n, r in results.items() if r.meta.get("bench", {}) != used]
    bench = _bench_table(used)
    summary.wall_total = time.perf_counter() - t_start  # the report states the time up to here
    html = render_report(summary, pngs, bench, other_bench=other)
    files.append(_write_text(out / "report.html", html))
    summary.files = files
    summary.wall_total = time.perf_counter() - t_start
    stream.write(summary_text(summary))
    stream.flush()
    return summary
