"""Running experiments for the reproduction: a process pool (or in-process), with progress."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

from servofunnel.errors import UserError
from servofunnel.paper.progress import Progress
from servofunnel.sim.results import Result
from servofunnel.studies.backends import die_with_parent

__all__ = [
    "JobQueue",
    "RunPool",
    "gather",
    "preload",
    "resolve_jobs",
    "sensitivity_task",
    "with_progress",
]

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
        self.changed = threading.Condition(threading.RLock())
        """Notified whenever a task is submitted or finishes, or a :class:`JobQueue` of
        this pool changes."""
        self._outstanding = 0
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
            return self._track(self._ex.submit(_work, task))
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
            return self._track(self._ex.submit(fn, *args))
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # handed to the caller through the future
            fut.set_exception(exc)
        return fut

    @property
    def outstanding(self) -> int:
        """Tasks submitted to the workers and not finished (queued or running)."""
        return self._outstanding

    def _track(self, fut: Future) -> Future:
        with self.changed:
            self._outstanding += 1
            self.changed.notify_all()
        fut.add_done_callback(self._finished)
        return fut

    def _finished(self, _fut: Future) -> None:
        with self.changed:
            self._outstanding -= 1
            self.changed.notify_all()

    def shutdown(self) -> None:
        """Cancel what is still queued and wait for the workers to end."""
        if self._ex is not None:
            self._ex.shutdown(wait=True, cancel_futures=True)


class JobQueue:
    """Jobs that the workers and this process share: figures, after the simulations.

    The workers get a job (from the front) only when the pool is about to run dry (fewer
    than ``jobs + 1`` tasks outstanding), so the simulations queued before always go
    first; this process takes jobs from the back (:meth:`take`) and runs them itself
    meanwhile. With one job (no workers) every job is this process's.

    Parameters
    ----------
    pool : RunPool
        The pool whose idle workers take jobs.
    """

    def __init__(self, pool: RunPool):
        self._pool = pool
        self._items: deque[tuple[str, Callable[..., Any], tuple[Any, ...]]] = deque()
        self._sent: dict[str, Future] = {}
        self._closed = False
        self._error: tuple[str, BaseException] | None = None
        self._thread: threading.Thread | None = None

    def __len__(self) -> int:
        """Jobs queued and not yet taken (by a worker or :meth:`take`)."""
        with self._pool.changed:
            return len(self._items)

    def put(self, key: str, fn: Callable[..., Any], *args: Any) -> None:
        """Queue ``fn(*args)`` (module level, picklable) under ``key`` (unique).

        Parameters
        ----------
        key : str
            The job's name in :meth:`collect`.
        fn : callable
            A module-level function.
        *args : object
            Its positional arguments (picklable).
        """
        with self._pool.changed:
            self._items.append((key, fn, args))
            self._pool.changed.notify_all()
            # started with the first job, so no thread runs while the pool forks its workers
            if self._thread is None and self._pool._ex is not None and not self._closed:
                self._thread = threading.Thread(target=self._feed, name="job-feeder", daemon=True)
                self._thread.start()

    def take(self, keep: int = 0) -> tuple[str, Callable[..., Any], tuple[Any, ...]] | None:
        """The last queued job not yet given to a worker, or ``None`` if there is none.

        Parameters
        ----------
        keep : int
            Take nothing while only ``keep`` jobs (or fewer) are queued: those are left
            to the workers.

        Returns
        -------
        tuple of (str, callable, tuple) or None
            ``(key, fn, args)``: the caller runs it.
        """
        with self._pool.changed:
            if len(self._items) <= keep:
                return None
            self._pool.changed.notify_all()
            return self._items.pop()

    def _feed(self) -> None:
        pool = self._pool
        while True:
            with pool.changed:
                while not self._closed and not (self._items and pool.outstanding < pool.jobs + 1):
                    pool.changed.wait()
                if self._closed:
                    return
                key, fn, args = self._items.popleft()
                pool.changed.notify_all()
            try:
                fut = pool.submit_call(fn, *args)  # outside the lock the pool's callbacks take
            except BaseException as exc:  # e.g. a worker died: the pool takes no more tasks
                with pool.changed:
                    self._error = (key, exc)
                    self._closed = True
                    pool.changed.notify_all()
                return
            with pool.changed:
                self._sent[key] = fut

    def close(self) -> None:
        """Stop giving jobs to the workers (the queued ones stay for :meth:`take`)."""
        with self._pool.changed:
            self._closed = True
            self._pool.changed.notify_all()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def collect(self) -> dict[str, Any]:
        """Stop feeding, run what is still queued here, wait for the jobs the workers took.

        Returns
        -------
        dict of str to object
            Key -> the job's return value, for every job put.

        Raises
        ------
        RuntimeError
            If a job failed, naming it and the exception (chained).
        """
        self.close()
        if self._error is not None:
            key, exc = self._error
            raise RuntimeError(f"{key} failed: {type(exc).__name__}: {exc}") from exc
        out = {}
        while (job := self.take()) is not None:
            key, fn, args = job
            try:
                out[key] = fn(*args)
            except Exception as exc:
                raise RuntimeError(f"{key} failed: {type(exc).__name__}: {exc}") from exc
        for key, fut in self._sent.items():
            try:
                out[key] = fut.result()
            except Exception as exc:
                raise RuntimeError(f"{key} failed: {type(exc).__name__}: {exc}") from exc
        return out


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
