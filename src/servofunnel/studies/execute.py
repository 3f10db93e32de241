"""Running a study: batches on this process, a local process pool or a Dask cluster.

Workers receive batches of experiment documents and return one small record per run
(status, metrics over the experiment's own windows, the time the error left the funnel,
error text, wall time); the client alone writes the results
(:mod:`servofunnel.studies.store`), one Parquet part per finished batch, compacted as the
study grows. Nothing is shared between workers but the batches and their results, so the
same code runs on a process pool or on any Dask cluster
(:mod:`servofunnel.studies.backends`).

:func:`run_study` runs a study file; :func:`run_configs` runs a list of experiment
configs built by the caller (e.g. a calibration); both resume: runs already in the
directory are not computed again.

Per-process simulator cache
---------------------------
Building a :class:`~servofunnel.sim.simulator.Simulator` costs more than running it (the bench's
plant block is a long symbolic expression; its compiled kernel is cached on disk, but
the expression is rebuilt and hashed every time). A worker therefore keeps one built
simulator per structure (:func:`~servofunnel.studies.plan.structure_key`) and *rebinds*
it to each new run, at the run's rate: new bench and controller objects, their sensor,
actuator and controller blocks, and the plant block with the new run's parameter vector
``plant.block_parameters(dt)`` and initial state ``plant.x0()`` (the documented contents
of :meth:`Plant.sample_block <servofunnel.sim.bench.plant.Plant.sample_block>`). The
sampling rate is a number of the compiled map, not structure, so a sweep over rates
compiles once. Rebinding is safe only if the compiled code is identical; it is checked,
not assumed: the blocks' functions are compared with the bound ones on every run (the
same object for the bench's blocks, which are built once per structure; else compared
as serialised CasADi functions), and the first time a structure is reused with a
different bench the plant block is looked up and compared too. Any difference builds a
fresh simulator. Results are bit-identical to
:func:`~servofunnel.experiments.build.simulate_experiment`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from servofunnel.errors import UserError
from servofunnel.sim.metrics import PAPER_METRICS as METRICS
from servofunnel.studies.backends import ClusterError, open_backend
from servofunnel.studies.progress import Progress

__all__ = [
    "METRICS",
    "ClusterError",
    "Progress",
    "StudySummary",
    "execute_batches",
    "run_batch",
    "run_configs",
    "run_plan",
    "run_study",
    "simulate_cached",
]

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
    differs = entry.sim.rebind(bench, ctrl, check_plant=check_plant, rate=cfg["rate"])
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


def execute_batches(
    payloads: Iterable[Any],
    on_result: Callable[[int, Any], None],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    fn: Callable[[Any], Any] = run_batch,
) -> None:
    """Compute batches in parallel and hand each finished batch to ``on_result``.

    Parameters
    ----------
    payloads : iterable of batches
        Arguments of ``fn`` (consumed lazily: at most a few batches per worker are in
        flight).
    on_result : callable
        ``on_result(batch_index, result)``, called in the client process as batches
        finish (in completion order).
    workers : int, optional
        Local worker processes (default: all cores; 0 or 1 computes in this process).
        Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``): the batches run on
        its workers and their results come back to this process.
    fn : callable
        The function computed per batch (default :func:`run_batch`; picklable).

    Raises
    ------
    UserError
        If the scheduler address is malformed or cannot be reached.
    ClusterError
        If the scheduler is lost or a batch keeps killing its workers (one line).
    """
    with open_backend(workers, scheduler) as backend:
        backend.run(payloads, on_result, fn)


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
    damaged : tuple of str
        Part files found damaged (unreadable) and moved to ``DIR/damaged/``; their runs
        were computed again.
    slots : int
        Batches the backend computed at once (local workers or the cluster's threads).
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
    damaged: tuple[str, ...] = ()
    slots: int = 1


def _check_batch_size(batch_size: int | None) -> None:
    if batch_size is None:
        return
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 0:
        raise UserError(f"batch_size: must be an integer >= 0 (0: automatic), got {batch_size!r}")


def run_plan(
    plan: Any,
    out: str | os.PathLike[str],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Any = sys.stderr,
    batch_size: int = 0,
) -> StudySummary:
    """Compute the runs of ``plan`` that ``out`` does not hold yet.

    Parameters
    ----------
    plan : Plan
        From :func:`~servofunnel.studies.plan.expand` or
        :func:`~servofunnel.studies.plan.plan_configs`.
    out : str or os.PathLike
        The study directory; one process at a time may write it (a second one gets a
        :class:`UserError`).
    scheduler, workers, progress, batch_size
        As for :func:`run_study` (``batch_size`` 0: automatic).

    Returns
    -------
    StudySummary
    """
    from servofunnel.studies.plan import batches
    from servofunnel.studies.store import StudyStore

    _check_batch_size(batch_size)
    if workers is not None and (isinstance(workers, bool) or int(workers) < 0):
        raise UserError(f"workers: must be >= 0, got {workers!r}")
    store = StudyStore(out)
    with store.lock():
        store.start(plan)
        done = store.done_ids(repair=True)
        damaged = tuple(str(p) for p, _ in store.damaged)
        todo = [r for r in plan.runs if r.run_id not in done]
        bar = Progress(len(todo), len(plan) - len(todo), stream=progress)
        by_id = {r.run_id: r for r in todo}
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
        slots = 0
        try:
            if todo:
                with open_backend(workers, scheduler) as backend:
                    slots = backend.slots
                    groups = batches(todo, workers=slots, batch_size=batch_size)
                    backend.run((as_payload(g) for g in groups), on_result, run_batch)
        finally:
            bar.close()
        store.compact()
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
        damaged,
        slots,
    )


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
        Batches are sized for the cluster's worker threads.
    workers : int, optional
        Local worker processes (default: all cores; 0 or 1: this process).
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
    UserError
        If ``batch_size`` or ``workers`` is out of range, the scheduler address is bad
        or unreachable, or another process is writing ``out``.
    ClusterError
        If the scheduler is lost mid-study (finished batches are kept).
    """
    from servofunnel.config.schema import ConfigError
    from servofunnel.studies.plan import expand
    from servofunnel.studies.schema import Study, load_study

    _check_batch_size(batch_size)
    study = source if isinstance(source, Study) else load_study(source)
    try:
        plan = expand(study)
    except ConfigError as exc:
        raise (exc.with_file(study.source) if study.source else exc) from None
    size = study.batch_size if batch_size is None else batch_size
    return run_plan(plan, out, scheduler=scheduler, workers=workers, progress=progress,
                    batch_size=size)


def run_configs(
    configs: Sequence[Mapping[str, Any]],
    out: str | os.PathLike[str],
    *,
    values: Sequence[Mapping[str, Any]] | None = None,
    ids: Sequence[str] | None = None,
    name: str = "configs",
    description: str = "",
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Any = sys.stderr,
    batch_size: int = 0,
) -> StudySummary:
    """Run a list of experiment configs into a study directory (resumable).

    The Python face for callers that build their runs themselves (e.g. a calibration:
    candidate benches x runs x seeds): each config is one run, stored like a study's
    (:class:`~servofunnel.studies.store.StudyStore`, readable with ``study-report``),
    and computed only if ``out`` does not hold it yet.

    Parameters
    ----------
    configs : sequence of mapping
        Resolved experiment configs (``Experiment.config``) or experiment documents.
        An invalid one is recorded as a run with status ``invalid`` and its error.
    out : str or os.PathLike
        The study directory.
    values : sequence of mapping, optional
        Per run, extra columns to store (``{"candidate": 12, "seed": 3}``).
    ids : sequence of str, optional
        Per run, its id (unique). Default: a hash of the config, so the same config is
        the same run across calls.
    name, description : str
        Stored in the manifest.
    scheduler, workers, progress, batch_size
        As for :func:`run_study`.

    Returns
    -------
    StudySummary

    Raises
    ------
    UserError
        If ``values`` or ``ids`` do not match ``configs``, ids repeat, or an option is
        out of range.
    """
    from servofunnel.studies.plan import plan_configs

    plan = plan_configs(configs, values=values, ids=ids, name=name, description=description)
    return run_plan(plan, out, scheduler=scheduler, workers=workers, progress=progress,
                    batch_size=batch_size)
