"""Running experiments for the reproduction: a process pool (or in-process), with progress."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

from servofunnel.errors import UserError
from servofunnel.paper.progress import Progress
from servofunnel.sim.results import Result
from servofunnel.studies.backends import die_with_parent

__all__ = ["RunPool", "gather", "preload", "resolve_jobs", "sensitivity_task", "with_progress"]

_KEEP_SIGNALS: tuple[str, ...] = ("y", "y_ref", "e", "psi", "u")
"""Signals returned from the workers: what the figures and findings read."""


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


def sensitivity_task(values: dict[str, Any], seed: int) -> tuple[list[Any], float]:
    """Every paper run on the twin with ``values`` changed, and the findings on them.

    Runs on a worker: only the findings travel back, not the runs. The worker keeps one
    compiled simulator per structure and paper run and rebinds it to each new bench
    (:func:`servofunnel.paper.calibration.simulate_paper_runs`), which gives the same
    signals as running the shipped experiments with ``bench.<value>=...`` overrides.

    Parameters
    ----------
    values : dict
        ``torsional_bench`` keywords that differ from the documented twin.
    seed : int
        Noise seed of every run (the paper's experiments all use one seed).

    Returns
    -------
    tuple of (list of Finding, float)
        The findings (:func:`servofunnel.paper.findings.evaluate_findings`) and the wall
        time of the task in s.
    """
    from servofunnel.paper.calibration import simulate_paper_runs
    from servofunnel.paper.findings import evaluate_findings

    t0 = time.perf_counter()
    found = evaluate_findings(simulate_paper_runs(values, seed))
    return found, time.perf_counter() - t0


def preload() -> None:
    """Import what the workers use, so workers forked afterwards start with it loaded.

    The experiments and simulator modules, the paper's run code, Parquet I/O and
    matplotlib (Agg) with its font cache cost about 1 s of CPU per process to import; with
    the ``fork`` start method every worker inherits them from this process instead.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot
    import pyarrow.parquet  # noqa: F401

    import servofunnel.experiments.build
    import servofunnel.paper.calibration
    import servofunnel.sim.simulator  # noqa: F401


def _init_worker(parent_pid: int) -> None:
    """A worker ends with the reproduction that started it; Ctrl-C is the parent's to handle."""
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class RunPool:
    """A process pool over ``jobs`` workers, or in-process execution for ``jobs == 1``.

    Parameters
    ----------
    jobs : int
        Number of worker processes (>= 1, see :func:`resolve_jobs`); 1 runs every task
        in this process.
    """

    def __init__(self, jobs: int):
        self.jobs = jobs
        self._ex: ProcessPoolExecutor | None = None
        if jobs > 1:
            # fork on Linux: the workers are children of this process, so they die with it
            # (PR_SET_PDEATHSIG) and no forkserver outlives a killed reproduction
            linux = sys.platform.startswith("linux")
            ctx = mp.get_context("fork" if linux else "spawn")
            self._ex = ProcessPoolExecutor(
                max_workers=jobs,
                mp_context=ctx,
                initializer=_init_worker,
                initargs=(os.getpid(),),
            )

    def submit(self, task: tuple[str, tuple[str, ...], str | None]) -> Future:
        """Run one experiment on a worker, or here for one job.

        Parameters
        ----------
        task : tuple of (str, tuple of str, str or None)
            The shipped experiment's name, its ``key=value`` overrides, and the run
            directory to write (``None``: simulate only, write nothing).

        Returns
        -------
        concurrent.futures.Future
            Resolves to ``(result, wall time in s)``; the result keeps only the signals
            ``y, y_ref, e, psi, u``. An exception of the run is set on the future.
        """
        if self._ex is not None:
            return self._ex.submit(_work, task)
        fut: Future = Future()
        try:
            fut.set_result(_work(task))
        except BaseException as exc:  # handed to the caller through the future
            fut.set_exception(exc)
        return fut

    def submit_call(self, fn: Callable[..., Any], *args: Any) -> Future:
        """Run ``fn(*args)`` (a module-level function) on a worker, or here for one job.

        Parameters
        ----------
        fn : callable
            A module-level (picklable) function.
        *args : object
            Its positional arguments (picklable).

        Returns
        -------
        concurrent.futures.Future
            Resolves to ``fn(*args)``, or carries its exception.
        """
        if self._ex is not None:
            return self._ex.submit(fn, *args)
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # handed to the caller through the future
            fut.set_exception(exc)
        return fut

    def shutdown(self) -> None:
        if self._ex is not None:
            self._ex.shutdown(wait=True, cancel_futures=True)


def resolve_jobs(jobs: int) -> int:
    """The number of workers to use for a ``jobs`` setting.

    Parameters
    ----------
    jobs : int
        Number of workers, >= 0; 0 means all cores this process may run on.

    Returns
    -------
    int
        The number of workers, >= 1.

    Raises
    ------
    UserError
        If ``jobs`` is not an integer >= 0.
    """
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 0:
        raise UserError(f"jobs: must be an integer >= 0 (0: all cores), got {jobs!r}")
    if jobs == 0:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # pragma: no cover - not Linux
            return max(1, os.cpu_count() or 1)
    return jobs


def gather(
    futures: Sequence[Future], what: Sequence[str], progress: Progress
) -> list[tuple[Result, float]]:
    """Wait for every future, in order, and close the progress display.

    Parameters
    ----------
    futures : sequence of concurrent.futures.Future
        Futures of :meth:`RunPool.submit`.
    what : sequence of str
        A label per future, named in the error of a failed run.
    progress : Progress
        The progress display, closed once all have finished.

    Returns
    -------
    list of (Result, float)
        Each run's result and wall time in s, in the order of ``futures``.

    Raises
    ------
    RuntimeError
        If a run failed, naming its label and the exception (chained).
    """
    out = []
    for fut, label in zip(futures, what):
        try:
            out.append(fut.result())
        except Exception as exc:
            raise RuntimeError(f"run {label} failed: {type(exc).__name__}: {exc}") from exc
    progress.close()
    return out


def with_progress(futures: Iterable[Future], progress: Progress, step: int = 1) -> None:
    """Advance ``progress`` by ``step`` as each future finishes.

    Parameters
    ----------
    futures : iterable of concurrent.futures.Future
        The futures to watch (a future already finished counts at once).
    progress : Progress
        The progress display; :meth:`~servofunnel.paper.progress.Progress.update` is
        called once per finished future.
    step : int
        Steps per future (e.g. the simulations a task runs).
    """
    for fut in futures:
        fut.add_done_callback(lambda _f: progress.update(step))
