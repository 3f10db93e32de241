"""Running a study: batches on a local process pool or on a Dask cluster.

Workers receive batches of experiment documents and return one small record per run
(status, metrics, the time the error left the funnel, error text, wall time); the client
alone writes the results (:mod:`servofunnel.studies.store`), one Parquet part per
finished batch. Nothing is shared between workers but the batches and their results, so
the same code runs on a process pool or on any Dask cluster.

Per-process simulator cache
---------------------------
Building a :class:`~servofunnel.sim.simulator.Simulator` costs more than running it (the bench's
plant block is a long symbolic expression; its compiled kernel is cached on disk, but
the expression is rebuilt and hashed every time). A worker therefore keeps one built
simulator per structure (:func:`~servofunnel.studies.plan.structure_key`) and *rebinds*
it to each new run: new bench and controller objects, new sensor, actuator and
controller blocks (cheap), and the cached plant block with the new run's parameter
vector ``plant.block_p`` and initial state ``plant.x0()`` (the documented contents of
:meth:`Plant.sample_block <servofunnel.sim.bench.plant.Plant.sample_block>`). Rebinding is
safe only if the compiled code is identical; it is checked, not assumed: the cheap
blocks' functions are compared with the cached ones (serialised CasADi functions) on
every run, and the first time a structure is reused with a different bench the plant
block is built once and compared too. Any difference builds a fresh simulator. Results
are bit-identical to :func:`~servofunnel.experiments.build.simulate_experiment`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from servofunnel.errors import UserError
from servofunnel.sim.metrics import PAPER_METRICS as METRICS

__all__ = [
    "Progress",
    "StudySummary",
    "execute_batches",
    "run_batch",
    "run_study",
    "simulate_cached",
]

"""The four metrics of every run (SPEC section 8)."""

DASK_CONNECT_TIMEOUT = "10s"
"""How long ``--scheduler`` waits for the scheduler to answer."""

_local = threading.local()


@dataclasses.dataclass
class _Entry:
    sim: Any
    bench_cfg: dict[str, Any]
    plant_verified: bool = False
    reuse_ok: bool = True


def _cache() -> dict[str, _Entry]:
    c = getattr(_local, "cache", None)
    if c is None:
        c = _local.cache = {}
    return c


def clear_cache() -> None:
    """Forget this thread's built simulators (tests and benchmarks)."""
    _local.cache = {}


def _fresh(cfg: dict, bench: Any, ctrl: Any) -> Any:
    from servofunnel.sim.simulator import Simulator

    return Simulator(bench, ctrl, cfg["rate"], stop_on_exit=cfg["stop_on_exit"])


def _rebind(entry: _Entry, cfg: dict, bench: Any, ctrl: Any) -> Any | None:
    """The cached simulator bound to a new bench and controller, or None if unsafe.

    The plant block (the expensive one) is compared once per new bench configuration of
    a structure; see :meth:`Simulator.rebind <servofunnel.sim.simulator.Simulator.rebind>`.
    """
    check_plant = cfg["bench"] != entry.bench_cfg and not entry.plant_verified
    differs = entry.sim.rebind(bench, ctrl, check_plant=check_plant)
    if differs is not None:
        if differs == "plant":
            entry.reuse_ok = False
        return None
    if check_plant:
        entry.plant_verified = True
    return entry.sim


def simulate_cached(cfg: dict) -> Any:
    """Simulate a resolved experiment config, reusing this thread's built simulators.

    Parameters
    ----------
    cfg : dict
        A resolved experiment config (``Experiment.config``).

    Returns
    -------
    Result
        The same status, events and (bit-identical) signals as
        :func:`~servofunnel.experiments.build.simulate_experiment`, without its ``meta``:
        compute the metrics over the config's ``transient`` and ``stationary`` windows
        (as :func:`run_batch` does), not with ``Result.metrics()``'s defaults.
    """
    from servofunnel.experiments.build import build_bench, build_controller
    from servofunnel.studies.plan import structure_key

    bench = build_bench(cfg)
    ctrl = build_controller(cfg)
    key = structure_key(cfg)
    cache = _cache()
    entry = cache.get(key)
    sim = None
    if entry is not None and entry.reuse_ok:
        sim = _rebind(entry, cfg, bench, ctrl)
    if sim is None:
        sim = _fresh(cfg, bench, ctrl)
        if sim.compiled_controller and (entry is None or entry.reuse_ok):
            cache[key] = _Entry(sim, dict(cfg["bench"]))
    return sim.run(cfg["duration"], cfg["seed"])


def _outcome(res: Any, cfg: dict[str, Any]) -> dict[str, Any]:
    """The record of one run: its metrics over the experiment's own windows."""
    from servofunnel.sim.metrics import paper_metrics

    m = paper_metrics(res.t, res.signals["u"], res.signals["e"],
                      transient=tuple(cfg["transient"]), stationary=tuple(cfg["stationary"]))
    t_left = math.nan
    t_event = math.nan
    message = ""
    for ev in res.events:
        if ev.kind == "left_funnel" and math.isnan(t_left):
            t_left = float(ev.t)
        if ev.kind == res.status:
            t_event, message = float(ev.t), ev.message
    out: dict[str, Any] = {"status": str(res.status)}
    out.update({k: float(m.get(k, math.nan)) for k in METRICS})
    out.update(
        t_left_funnel=t_left,
        t_end=float(res.t[-1]) if len(res.t) else math.nan,
        t_event=t_event,
        error=message if res.status not in ("ok", "left_funnel") else "",
    )
    return out


def run_batch(batch: Sequence[tuple[str, dict, str]]) -> list[dict[str, Any]]:
    """Compute one batch of runs (the function shipped to workers).

    Parameters
    ----------
    batch : sequence of (run_id, experiment document, error)
        The runs; a non-empty ``error`` marks a run whose config is invalid (it is not
        simulated, its record carries the error).

    Returns
    -------
    list of dict
        Per run: ``run_id``, ``status`` (``ok``, ``left_funnel``, ``diverged``,
        ``newton_failed``, ``nonfinite``, ``invalid`` or ``error``), the four metrics,
        ``t_left_funnel``, ``t_end`` (last sample), ``t_event``, ``error`` (text, empty
        when none), ``wall_time`` and ``cpu_time`` (s, this thread's CPU time: on a
        loaded machine the difference is time spent waiting for a core) and ``worker``
        (host:pid).
    """
    from servofunnel.experiments.build import load_experiment

    worker = f"{socket.gethostname()}:{os.getpid()}"
    out = []
    for rid, doc, error in batch:
        t0, c0 = time.perf_counter(), time.thread_time()
        if error:
            rec = {"status": "invalid", "error": error}
        else:
            try:
                cfg = load_experiment(doc).config
                rec = _outcome(simulate_cached(cfg), cfg)
            except UserError as exc:
                rec = {"status": "invalid", "error": str(exc)}
            except Exception as exc:  # a failed run is recorded, not dropped
                rec = {"status": "error", "error": f"{type(exc).__name__}: {exc}"}
        for k in (*METRICS, "t_left_funnel", "t_end", "t_event"):
            rec.setdefault(k, math.nan)
        rec.update(
            run_id=rid,
            wall_time=time.perf_counter() - t0,
            cpu_time=time.thread_time() - c0,
            worker=worker,
        )
        out.append(rec)
    return out


class Progress:
    """A one-line progress bar with rate and ETA on stderr (no dependency).

    Parameters
    ----------
    total : int
        Runs to compute.
    done : int
        Runs already in the store (shown, not counted in the rate).
    stream : file-like, optional
        Where to write (default ``sys.stderr``); ``None`` disables output.
    min_interval : float
        Seconds between redraws.
    """

    def __init__(
        self, total: int, done: int = 0, stream: Any = sys.stderr, min_interval: float = 0.2
    ) -> None:
        self.total = int(total)
        self.skipped = int(done)
        self.count = 0
        self.failed = 0
        self.stream = stream
        self.min_interval = float(min_interval)
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    def update(self, n: int, failed: int = 0) -> None:
        """Count ``n`` finished runs (``failed`` of them failed) and redraw.

        Parameters
        ----------
        n : int
            Runs finished.
        failed : int
            Of these, runs with status ``error`` or ``invalid``.
        """
        self.count += n
        self.failed += failed
        now = time.perf_counter()
        if now - self._last >= self.min_interval or self.count >= self.total:
            self._last = now
            self._draw(final=False)

    def line(self) -> str:
        """The current progress line.

        Returns
        -------
        str
        """
        el = time.perf_counter() - self.t0
        rate = self.count / el if el > 0 else 0.0
        left = self.total - self.count
        eta = left / rate if rate > 0 else math.inf
        width = 24
        frac = self.count / self.total if self.total else 1.0
        bar = "#" * int(frac * width) + "." * (width - int(frac * width))
        extra = f", {self.skipped} already done" if self.skipped else ""
        fail = f", {self.failed} failed" if self.failed else ""
        return (
            f"[{bar}] {self.count}/{self.total} runs{extra}{fail}  {rate:.1f} runs/s  "
            f"ETA {_fmt_time(eta)}  elapsed {_fmt_time(el)}"
        )

    def _draw(self, final: bool) -> None:
        if self.stream is None:
            return
        if self._tty:
            self.stream.write("\r" + self.line() + ("\n" if final else ""))
        elif final or self.count >= self.total:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Draw the final line."""
        if self.stream is not None and self._tty:
            self._draw(final=True)
        elif self.stream is not None and self.count < self.total:
            self._draw(final=True)


def _fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    s = round(s)
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


def _init_worker() -> None:
    # Ctrl-C goes to the whole process group; the client handles it and keeps every
    # finished part, workers just stop with the pool.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def execute_batches(
    payloads: Sequence[list[tuple[str, dict, str]]],
    on_result: Callable[[int, list[dict[str, Any]]], None],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
) -> None:
    """Compute batches in parallel and hand each finished batch to ``on_result``.

    Parameters
    ----------
    payloads : sequence of batches
        Arguments of :func:`run_batch`.
    on_result : callable
        ``on_result(batch_index, records)``, called in the client process as batches
        finish (in completion order).
    workers : int, optional
        Local worker processes (default: all cores; 0 or 1 computes in this process).
        Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``): the batches run on
        its workers and their results come back to this process.

    Raises
    ------
    UserError
        If the scheduler cannot be reached or dask.distributed is not installed.
    """
    if not payloads:
        return
    if scheduler:
        _run_dask(payloads, on_result, scheduler)
        return
    n = (os.cpu_count() or 1) if workers is None else int(workers)
    if n <= 1 or len(payloads) == 1:
        for i, p in enumerate(payloads):
            on_result(i, run_batch(p))
        return
    _run_pool(payloads, on_result, min(n, len(payloads)))


def _run_pool(payloads: Sequence[Any], on_result: Callable, n: int) -> None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("fork") if sys.platform.startswith("linux") else mp.get_context()
    ex = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_init_worker)
    try:
        pending = {ex.submit(run_batch, p): i for i, p in enumerate(payloads)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                on_result(i, fut.result())
    except BaseException:
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)


def _run_dask(payloads: Sequence[Any], on_result: Callable, address: str) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - dask is an optional dependency
        raise UserError(
            "--scheduler needs dask.distributed (pip install 'dask[distributed]')"
        ) from None
    try:
        client = Client(address, timeout=DASK_CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as exc:
        raise UserError(f"--scheduler {address}: cannot connect ({exc})") from None
    try:
        futures = client.map(run_batch, list(payloads), pure=False, retries=2)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in as_completed(futures):
                on_result(index[fut.key], fut.result())
        except BaseException:
            client.cancel(futures)
            raise
    finally:
        client.close()


def as_payload(runs: Iterable[Any]) -> list[tuple[str, dict, str]]:
    """Runs (:class:`~servofunnel.studies.plan.RunSpec`) -> the arguments of :func:`run_batch`.

    Parameters
    ----------
    runs : iterable of RunSpec
        The runs of one batch.

    Returns
    -------
    list of (run_id, doc, error)
    """
    return [(r.run_id, r.doc, r.error) for r in runs]


@dataclasses.dataclass(frozen=True)
class StudySummary:
    """What :func:`run_study` did.

    Attributes
    ----------
    directory : str
        The study directory.
    total : int
        Runs in the plan.
    skipped : int
        Runs already in the store before this call.
    computed : int
        Runs computed by this call.
    failed : int
        Of these, runs with status ``error`` or ``invalid``.
    batches : int
        Batches computed by this call.
    wall_time : float
        Seconds spent computing.
    compute_time : float
        Sum of the runs' wall times (for the scheduling overhead).
    cpu_time : float
        Sum of the runs' CPU times.
    """

    directory: str
    total: int
    skipped: int
    computed: int
    failed: int
    batches: int
    wall_time: float
    compute_time: float
    cpu_time: float = 0.0


def run_study(
    source: Any,
    out: str | os.PathLike[str],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Any = sys.stderr,
    batch_size: int | None = None,
) -> StudySummary:
    """Run a study into ``out``, computing only the runs not already there.

    Parameters
    ----------
    source : str, os.PathLike, mapping or Study
        A study file, a shipped study name, a parsed document, or a loaded study.
    out : str or os.PathLike
        The study directory (see :mod:`servofunnel.studies.store`).
    scheduler : str, optional
        A Dask scheduler address (``tcp://host:port``); default: local processes.
    workers : int, optional
        Local worker processes (default: all cores).
    progress : file-like or None
        Where the progress bar goes (default stderr; ``None``: silent).
    batch_size : int, optional
        Runs per batch (default: the study's ``batch_size``, 0 = automatic).

    Returns
    -------
    StudySummary

    Raises
    ------
    ConfigError
        If the study file is invalid (one line).
    """
    from servofunnel.config.schema import ConfigError
    from servofunnel.studies.plan import batches, expand
    from servofunnel.studies.schema import Study, load_study
    from servofunnel.studies.store import StudyStore

    study = source if isinstance(source, Study) else load_study(source)
    try:
        plan = expand(study)
    except ConfigError as exc:
        raise (exc.with_file(study.source) if study.source else exc) from None
    store = StudyStore(out)
    store.start(plan)
    done = store.done_ids()
    todo = [r for r in plan.runs if r.run_id not in done]
    n_workers = (os.cpu_count() or 1) if workers is None else max(1, int(workers))
    if scheduler:
        n_workers = max(n_workers, 2)
    size = study.batch_size if batch_size is None else batch_size
    groups = batches(todo, workers=n_workers, batch_size=size)
    bar = Progress(len(todo), len(plan) - len(todo), stream=progress)
    by_id = {r.run_id: r for r in plan.runs}
    stats = {"failed": 0, "computed": 0, "compute": 0.0, "cpu": 0.0, "batches": 0}

    def on_result(_i: int, records: list[dict[str, Any]]) -> None:
        rows = []
        for rec in records:
            spec = by_id[rec["run_id"]]
            rows.append({"run_id": spec.run_id, **spec.labels, **spec.values, **rec})
        store.write_part(rows)
        failed = sum(1 for r in records if r["status"] in ("error", "invalid"))
        stats["failed"] += failed
        stats["computed"] += len(records)
        stats["compute"] += sum(r["wall_time"] for r in records)
        stats["cpu"] += sum(r["cpu_time"] for r in records)
        stats["batches"] += 1
        bar.update(len(records), failed)

    t0 = time.perf_counter()
    try:
        execute_batches(
            [as_payload(g) for g in groups], on_result, workers=workers, scheduler=scheduler
        )
    finally:
        bar.close()
    return StudySummary(
        str(out),
        len(plan),
        len(plan) - len(todo),
        stats["computed"],
        stats["failed"],
        stats["batches"],
        time.perf_counter() - t0,
        stats["compute"],
        stats["cpu"],
    )
