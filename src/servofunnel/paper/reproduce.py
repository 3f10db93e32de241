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

Scheduling: the job is CPU-bound, so the point is that no process waits. The simulations
are queued on the workers first: the main runs, the sensitivity study (one task per
setting over the paper's runs, :func:`~servofunnel.paper.pool.sensitivity_task`, sending
back only the findings), then the side-by-side's seeds. The figures wait in a
:class:`~servofunnel.paper.pool.JobQueue`: a worker takes one (from the front) only when
it would otherwise run dry, this process draws them from the back meanwhile. The
sensitivity figure and the side-by-side's figures are queued as soon as their results are
in; until then this process leaves the last jobs to the workers, so that those are drawn
alongside the late figures instead of before them.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any, TextIO

from servofunnel.errors import UserError
from servofunnel.paper.benches import (
    SideBySide,
    draw_side_figures,
    load_shipped_bench,
    run_side_by_side,
    side_by_side_markdown,
)
from servofunnel.paper.figures import (
    draw_job,
    figure_jobs,
    sensitivity_figure,
)
from servofunnel.paper.findings import PAPER_RUNS, Finding, compare_table, evaluate_findings
from servofunnel.paper.pool import (
    JobQueue,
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


def _side_task(side: SideBySide, figdir: Path) -> dict[str, Path]:
    """The side-by-side's figures (a job: only the second bench's runs travel)."""
    return draw_side_figures(replace(side, runs={side.label: side.runs[side.label]}), figdir)


def _share_the_figures(
    queue: JobQueue,
    side_fut: Future | None,
    sfuts: Sequence[Future],
    figdir: Path,
    sensitivity: Any = None,
    reserve: int = 0,
) -> dict[str, Any]:
    """Draw queued figures here while the workers simulate; queue the late figures.

    The side-by-side's figures are queued as soon as its runs are in, the sensitivity
    figure as soon as the study is. This process takes jobs from the back of the queue,
    but while a late figure is still to come it leaves the last ``reserve`` jobs to the
    workers, so that they draw those while the late figure is drawn here, instead of
    waiting for it.

    Returns
    -------
    dict
        ``drawn``: key -> what the jobs run here returned; ``side``: the side-by-side (or
        None); ``study``: the sensitivity study (or None).
    """
    drawn: dict[str, Any] = {}
    side = study = None
    side_left = side_fut is not None
    study_left = sensitivity is not None
    while True:
        if side_left and side_fut.done():
            try:
                side, side_left = side_fut.result(), False
            except Exception as exc:
                msg = f"the paper's runs on the second bench failed: {type(exc).__name__}: {exc}"
                raise RuntimeError(msg) from exc
            queue.put("side", _side_task, side, figdir)
        if study_left and all(f.done() for f in sfuts):
            study, study_left = sensitivity(), False
            fig_job = (
                "sensitivity",
                sensitivity_figure,
                (study.rows, study.finding_ids, study.verdicts),
            )
            queue.put("sensitivity", draw_job, fig_job, figdir)
        job = queue.take(keep=reserve if side_left or study_left else 0)
        if job is not None:
            key, fn, args = job
            try:
                drawn[key] = fn(*args)
            except Exception as exc:
                raise RuntimeError(f"{key} failed: {type(exc).__name__}: {exc}") from exc
            continue
        if not (side_left or study_left):
            return {"drawn": drawn, "side": side, "study": study}
        waiting = [side_fut] if side_left else []
        waiting += [f for f in sfuts if not f.done()] if study_left else []
        wait(waiting, return_when=FIRST_COMPLETED)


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
    queue = JobQueue(pool)
    try:
        # the main runs first, then the sensitivity study (it does not need them), then
        # the side-by-side's seeds (they reuse the main runs); the figures go to a worker
        # only when it would otherwise wait: this process draws them meanwhile, from the
        # back of the queue, and the sensitivity figure while the seeds run
        t0 = time.perf_counter()
        bar = Progress(len(names), "runs       ", enabled=progress)
        futs = [pool.submit((n, (), str(out / "runs" / n))) for n in names]
        with_progress(futs, bar)
        sfuts = [pool.submit_call(sensitivity_task, {p: v}, seed) for p, v in todo]
        done = gather(futs, names, bar)
        wall_main = time.perf_counter() - t0
        results = {n: r for n, (r, _) in zip(names, done)}
        rows = [run_row(n, r, w) for n, (r, w) in zip(names, done)]
        sbar = None
        if todo:
            sbar = Progress(len(todo) * len(PAPER_RUNS), "sensitivity", enabled=progress)
            with_progress(sfuts, sbar, step=len(PAPER_RUNS))

        fjobs = figure_jobs(results)
        side_fut: Any = None
        if record is not None:
            call = partial(run_side_by_side, record, documented=[results], pool=pool)
            side_fut = helper.submit(call) if helper is not None else _now(call)
        for job in fjobs:
            queue.put(job[0], draw_job, job, figdir)
        findings = evaluate_findings(results) if complete else []
        cells = compare_table(results) if complete else []
        here = _share_the_figures(
            queue,
            side_fut,
            sfuts,
            figdir,
            sensitivity=partial(_sensitivity, settings, todo, sfuts, findings, sbar)
            if settings and complete
            else None,
            reserve=pool.jobs if pool.jobs > 1 else 0,
        )
        drawn = {**here.pop("drawn"), **queue.collect()}
        side, study = here["side"], here["study"]
        pngs = {job[0]: drawn[job[0]] for job in fjobs}
        if side is not None:
            pngs.update(drawn["side"])
        if study is not None:
            pngs["sensitivity"] = drawn["sensitivity"]
    finally:
        queue.close()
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
