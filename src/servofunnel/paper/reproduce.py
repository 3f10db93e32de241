"""``servofunnel reproduce``: every run of the paper on the simulated bench, and the report.

:func:`reproduce` runs the shipped experiment files (the paper's experiments) in a process pool,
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

Scheduling: every simulation and most figures run on the worker processes, queued so that
no worker waits: the main runs, one sensitivity setting per worker, the figures of the main
runs (this process draws those still queued, from the back of the queue), the
side-by-side's seeds, then the rest of the sensitivity study. A sensitivity setting is one
task over the paper's runs (:func:`~servofunnel.paper.pool.sensitivity_task`) that sends
back only the findings.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any, TextIO

from servofunnel.errors import UserError
from servofunnel.paper.benches import (
    draw_side_figures,
    load_shipped_bench,
    run_side_by_side,
    side_by_side_markdown,
)
from servofunnel.paper.figures import (
    FigureJob,
    draw_job,
    figure_jobs,
    save_figure,
    sensitivity_figure,
)
from servofunnel.paper.findings import PAPER_RUNS, Finding, compare_table, evaluate_findings
from servofunnel.paper.pool import (
    RunPool,
    gather,
    preload,
    resolve_jobs,
    sensitivity_task,
    with_progress,
)
from servofunnel.paper.progress import Progress
from servofunnel.paper.sensitivity import (
    SENSITIVITY_GRID,
    SENSITIVITY_RATIONALE,
    bench_table,
    sensitivity_settings,
)
from servofunnel.paper.summary import (
    METRIC_KEYS,
    ReproduceSummary,
    RunRow,
    SensitivityStudy,
    run_row,
    write_metrics_csv,
    write_sensitivity_csv,
)
from servofunnel.sim.files import atomic_write_text, clear_complete, mark_complete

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


def _write(path: Path, text: str) -> Path:
    atomic_write_text(path, text)
    return path


def _paper_seed() -> int:
    """The noise seed of the paper's runs (one for all of them, as shipped)."""
    from servofunnel.experiments.build import experiment_path, load_experiment

    seeds = {n: load_experiment(experiment_path(n)).config["seed"] for n in PAPER_RUNS}
    if len(set(seeds.values())) != 1:
        got = ", ".join(f"{n}={s}" for n, s in seeds.items())
        raise UserError(f"sensitivity: the paper's runs must share one noise seed, got {got}")
    return int(next(iter(seeds.values())))


def _draw_here_or_there(
    jobs: Sequence[FigureJob], futures: Sequence[Future], figdir: Path
) -> dict[str, Path]:
    """Each figure's PNG: the workers draw from the front, this process from the back.

    A job still queued (its future can be cancelled) is drawn here instead of waiting for
    a worker; the others are collected from the workers.
    """
    here: dict[str, Path] = {}
    for job, fut in zip(reversed(jobs), reversed(futures)):
        if fut.cancel():
            here[job[0]] = draw_job(job, figdir)
    out = {}
    for job, fut in zip(jobs, futures):
        if job[0] in here:
            out[job[0]] = here[job[0]]
            continue
        try:
            out[job[0]] = fut.result()
        except Exception as exc:
            raise RuntimeError(f"figure {job[0]} failed: {type(exc).__name__}: {exc}") from exc
    return out


def _now(call: Any) -> Future:
    """``call()`` run here, as a finished future."""
    fut: Future = Future()
    fut.set_result(call())
    return fut


def _sensitivity(
    settings: Sequence[tuple[str, Any, bool]],
    todo: Sequence[tuple[str, Any]],
    futures: Sequence[Future],
    findings: Sequence[Finding],
    progress: Progress | None,
) -> SensitivityStudy:
    """Collect the sensitivity tasks' findings into the study, in the settings' order."""
    from servofunnel.paper.findings import FINDINGS

    study = SensitivityStudy(finding_ids=[f"F{i + 1}" for i in range(len(FINDINGS))])
    by_setting: dict[tuple[str, Any], list[Finding]] = {}
    for (p, v), fut in zip(todo, futures):
        try:
            by_setting[(p, v)], wall = fut.result()
        except Exception as exc:
            raise RuntimeError(
                f"the paper's runs with bench.{p}={v} failed: {type(exc).__name__}: {exc}"
            ) from exc
        study.wall += wall
    if progress is not None:
        progress.close()
    study.n_runs = len(todo) * len(PAPER_RUNS)
    for p, v, d in settings:
        fl = list(findings) if d else by_setting[(p, v)]
        study.rows.append((p, v, d))
        study.verdicts.append([f.holds for f in fl])
        study.evidence.append([f.evidence for f in fl])
    return study


def reproduce(
    out: str | os.PathLike[str],
    jobs: int = 0,
    sensitivity: bool = True,
    *,
    experiments: Sequence[str] | None = None,
    sensitivity_grid: Mapping[str, Sequence[Any]] | None = None,
    progress: bool = True,
    stream: TextIO | None = None,
    second_bench: bool = True,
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
    second_bench : bool
        Also run the paper's runs on the shipped calibrated (or closest) bench of the
        calibration study, 5 noise seeds on both benches (:mod:`.benches`), and show the
        two side by side. Needs all paper runs; skipped if no record is shipped.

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
    from servofunnel.paper.report import comparison_markdown, render_report, summary_text

    t_start = time.perf_counter()
    stream = sys.stdout if stream is None else stream
    jobs = resolve_jobs(jobs)
    shipped = [n for n, _ in list_experiments()]
    names = list(shipped if experiments is None else experiments)
    unknown = [n for n in names if n not in shipped]
    if unknown:
        raise UserError(f"experiments: unknown {', '.join(unknown)} (known: {', '.join(shipped)})")
    out = Path(out)
    figdir = out / "figures"
    (out / "runs").mkdir(parents=True, exist_ok=True)
    figdir.mkdir(parents=True, exist_ok=True)
    clear_complete(out)  # marked complete again last, once every file below is rewritten
    settings = (
        sensitivity_settings(SENSITIVITY_GRID if sensitivity_grid is None else sensitivity_grid)
        if sensitivity
        else []
    )
    complete = set(PAPER_RUNS) <= set(names)
    todo = [(p, v) for p, v, d in settings if not d] if complete else []
    seed = _paper_seed() if todo else 0
    record = load_shipped_bench() if second_bench and complete else None

    preload()  # the workers are forked with the modules they use already imported
    pool = RunPool(min(jobs, max(1, len(names) + len(todo))))
    helper = ThreadPoolExecutor(1) if pool.jobs > 1 and record is not None else None
    try:
        # the main runs first, then one sensitivity task per worker so none waits for the
        # main runs' last results; then the figures of the main runs (drawn by the workers
        # and this process), the side-by-side's seeds, and the rest of the sensitivity study
        t0 = time.perf_counter()
        bar = Progress(len(names), "runs       ", enabled=progress)
        futs = [pool.submit((n, (), str(out / "runs" / n))) for n in names]
        with_progress(futs, bar)
        sfuts = [pool.submit_call(sensitivity_task, {p: v}, seed) for p, v in todo[: pool.jobs]]
        done = gather(futs, names, bar)
        wall_main = time.perf_counter() - t0
        results = {n: r for n, (r, _) in zip(names, done)}
        rows = [run_row(n, r, w) for n, (r, w) in zip(names, done)]

        fjobs = figure_jobs(results)
        ffuts = [pool.submit_call(draw_job, job, figdir) for job in fjobs]
        side_fut: Any = None
        if record is not None:
            call = partial(run_side_by_side, record, documented=[results], pool=pool)
            side_fut = helper.submit(call) if helper is not None else _now(call)
        findings = evaluate_findings(results) if complete else []
        cells = compare_table(results) if complete else []
        pngs = _draw_here_or_there(fjobs, ffuts, figdir)
        sfuts += [pool.submit_call(sensitivity_task, {p: v}, seed) for p, v in todo[pool.jobs :]]
        sbar = None
        if todo:
            sbar = Progress(len(todo) * len(PAPER_RUNS), "sensitivity", enabled=progress)
            with_progress(sfuts, sbar, step=len(PAPER_RUNS))
        side = side_fut.result() if side_fut is not None else None
        if side is not None:  # drawn while the workers run the sensitivity study
            pngs.update(draw_side_figures(side, figdir))
        study = None
        if settings and complete:
            study = _sensitivity(settings, todo, sfuts, findings, sbar)
            fig = sensitivity_figure(study.rows, study.finding_ids, study.verdicts)
            pngs["sensitivity"] = save_figure(fig, figdir / "sensitivity")[0]
    finally:
        if helper is not None:
            helper.shutdown(wait=False, cancel_futures=True)
        pool.shutdown()

    files = [write_metrics_csv(rows, out / "metrics.csv")]
    files += sorted(figdir.glob("*.png")) + sorted(figdir.glob("*.pdf"))
    if complete:
        files.append(_write(out / "comparison.md", comparison_markdown(cells, findings, rows)))
    if study is not None:
        files.append(write_sensitivity_csv(study, out / "sensitivity.csv"))
    if side is not None:
        files.append(_write(out / "benches.md", side_by_side_markdown(side)))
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
        side=side,
    )
    # the bench table shows the bench of the paper's runs (all use the documented defaults)
    ref = next((r for n, r in results.items() if n in PAPER_RUNS), None)
    ref = ref if ref is not None else next(iter(results.values()), None)
    used = dict(ref.meta.get("bench", {})) if ref is not None else {}
    other = [n for n, r in results.items() if r.meta.get("bench", {}) != used]
    bench = bench_table(used)
    summary.wall_total = time.perf_counter() - t_start  # the report states the time up to here
    html = render_report(summary, pngs, bench, other_bench=other)
    files.append(_write(out / "report.html", html))
    summary.files = files
    mark_complete(out, [str(Path(f).relative_to(out)) for f in files])
    summary.wall_total = time.perf_counter() - t_start
    stream.write(summary_text(summary))
    stream.flush()
    return summary
