"""Calibration of the twin to the paper's findings: screen, confirm, refine; resumable.

:func:`run_calibration` runs a calibration study (:mod:`.calibration_space`) in three
stages, every candidate bench running every run of the paper (:data:`.findings.PAPER_RUNS`,
14 runs of 15 s) and every finding F1 ... F14 evaluated on them:

1. **screen**: ``screen`` scrambled Sobol points of the hypothesis space, each with
   ``screen_seeds`` noise seeds (the shipped study: all 5, so whether a finding holds
   *robustly*, for 4 of 5 seeds (:func:`.findings.robust`), is known for every screened
   bench);
2. **confirm**: the ``confirm`` best of them completed to all ``seeds`` noise seeds
   (nothing to do when the screen already ran every seed);
3. **refine**: CMA-ES (``cma``) in the unit cube of the continuous axes around the best
   confirmed bench, its discrete choices (drive, delay, filter) fixed, every candidate on
   all seeds. CMA-ES because the score is noisy and non-smooth in ~20 continuous values
   and the budget is a few hundred evaluations; it needs no gradients and adapts its step
   to the scale of each direction.

The **score** of a bench over its seeds is ``sum_f (fraction of seeds on which f holds) +
timing``, ``timing = 0.5 (g(t_1, 5 s) + g(t_2, 10 s))`` with ``g(t, t*) =
exp(-((t - t*) / (0.2 t*))^2)`` (0 if the run never left): closeness of P_fb6's exit times
at 1 kHz and 2 kHz to the paper's "about 5 s" and "about 10 s". A finding thus weighs
more than the timing.

**On the studies engine.** The bench-seeds of a stage are cut into batches of
``(bench id, values, seed)`` and computed by a :mod:`servofunnel.studies.backends`
backend: this process, a pool of local worker processes that die with this one
(``jobs``), or the workers of a running Dask scheduler (``scheduler``). Batches hold whole
benches (a worker binds its compiled simulators to a bench once for all its seeds) and are
ordered by compiled structure, so each worker keeps reusing the simulators it compiled.

**Resumable.** Every finished batch is written atomically, as it arrives, as one JSON file
in ``out/evaluations/`` (:func:`servofunnel.sim.files.write_json_atomic`); a restarted
study reads them and computes only the bench-seeds that are missing. The refinement's
CMA-ES is seeded, so it asks for the same candidates again and finds them stored.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from servofunnel.errors import UserError
from servofunnel.paper.calibration_runs import (
    _structure,
    evaluate_batch,
    evaluate_bench,
    load_paper_runs,
    simulate_paper_runs,
)
from servofunnel.paper.calibration_space import (
    FINDING_IDS,
    TIMING_TARGETS,
    CalibrationError,
    CalibrationStudy,
    bench_id,
    load_calibration,
    unit_points,
)
from servofunnel.paper.findings import FB6_RUNS
from servofunnel.sim.files import write_json_atomic

__all__ = [
    "BATCH_BENCH_SEEDS",
    "FINDING_IDS",
    "TIMING_TARGETS",
    "CalibrationResult",
    "Evaluation",
    "calibrate",
    "evaluate_batch",
    "evaluate_bench",
    "run_calibration",
    "score",
    "simulate_paper_runs",
]

BATCH_BENCH_SEEDS = 10
"""Bench-seeds per batch at most (a few seconds of work: small enough that a killed study
loses little, large enough that the store is not thousands of tiny files)."""

TIMING_WIDTH = 0.2
"""Relative width of the timing term's Gaussian (1 s at 5 s, 2 s at 10 s)."""


# -- scores ---------------------------------------------------------------------------------


def _gauss(t: float | None, target: float) -> float:
    if t is None or not math.isfinite(t):
        return 0.0
    return math.exp(-(((t - target) / (TIMING_WIDTH * target)) ** 2))


def score(records: Sequence[Mapping[str, Any]]) -> float:
    """The score of a bench from its per-seed records (see the module docstring).

    Parameters
    ----------
    records : sequence of mapping
        :func:`evaluate_bench` results for the seeds evaluated; a record with an
        ``error`` scores 0.

    Returns
    -------
    float
        In ``[0, len(FINDING_IDS) + 1]``.
    """
    if not records:
        return 0.0
    total = 0.0
    for r in records:
        if r.get("error"):
            continue
        total += sum(bool(r["holds"].get(f)) for f in FINDING_IDS)
        t1, t2 = (r["t_exit"].get(n) for n in FB6_RUNS)
        total += 0.5 * (_gauss(t1, TIMING_TARGETS[0]) + _gauss(t2, TIMING_TARGETS[1]))
    return total / len(records)


# -- the store ------------------------------------------------------------------------------


@dataclass
class Evaluation:
    """A candidate bench and its evaluations so far.

    Attributes
    ----------
    id : str
        :func:`.calibration_space.bench_id` of :attr:`values`.
    stage : str
        Where it was first proposed: ``"screen"`` or ``"refine"``.
    point : dict
        Axis values.
    values : dict
        ``torsional_bench`` keyword arguments.
    seeds : dict
        Seed -> :func:`evaluate_bench` record.
    """

    id: str
    stage: str
    point: dict[str, Any]
    values: dict[str, Any]
    seeds: dict[int, dict[str, Any]] = field(default_factory=dict)

    @property
    def score(self) -> float:
        """:func:`score` over the seeds evaluated."""
        return score([self.seeds[s] for s in sorted(self.seeds)])

    def n_holds(self, fid: str) -> int:
        """On how many evaluated seeds finding ``fid`` holds.

        Parameters
        ----------
        fid : str
            A finding id, one of :data:`FINDING_IDS`.

        Returns
        -------
        int
            The number of seeds without an error on which the finding holds.
        """
        return sum(bool(r["holds"].get(fid)) for r in self.seeds.values() if not r.get("error"))

    def robust(self) -> dict[str, bool]:
        """Finding id -> holds robustly over the evaluated seeds (4 of 5)."""
        from servofunnel.paper.findings import robust

        n = len(self.seeds)
        return {f: n > 0 and robust(self.n_holds(f), n) for f in FINDING_IDS}


class _Store:
    """Evaluations in ``out/evaluations/batch-NNNNN.json`` (one atomic file per batch)."""

    def __init__(self, out: Path):
        self.dir = out / "evaluations"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.benches: dict[str, Evaluation] = {}
        self._n = 0
        for path in sorted(self.dir.glob("batch-*.json")):
            try:
                items = json.loads(path.read_text(encoding="utf-8"))
                n = int(path.stem.split("-", 1)[1])
            except (OSError, ValueError) as exc:
                raise CalibrationError(f"{path}: unreadable evaluation batch ({exc})") from None
            for it in items:
                ev = self.add(it["id"], it["stage"], it["point"], it["values"])
                ev.seeds[int(it["seed"])] = it["record"]
            self._n = max(self._n, n + 1)  # never over a stored batch, even with gaps

    def add(self, bid: str, stage: str, point: dict, values: dict) -> Evaluation:
        if bid not in self.benches:
            self.benches[bid] = Evaluation(bid, stage, dict(point), dict(values))
        return self.benches[bid]

    def write(self, items: list[dict[str, Any]]) -> None:
        if items:
            write_json_atomic(items, self.dir / f"batch-{self._n:05d}.json")
            self._n += 1


# -- batches on a studies backend -----------------------------------------------------------


def _batches(
    missing: Sequence[tuple[Evaluation, int]], slots: int
) -> list[list[tuple[str, dict, int]]]:
    """Whole benches per batch, ordered by compiled structure, at least ``4 slots`` batches
    when there are enough benches, at most :data:`BATCH_BENCH_SEEDS` bench-seeds each."""
    seeds: dict[str, list[int]] = {}
    evs: dict[str, Evaluation] = {}
    for ev, s in missing:
        seeds.setdefault(ev.id, []).append(s)
        evs[ev.id] = ev
    order = sorted(evs.values(), key=lambda ev: (repr(_structure(ev.values)), ev.id))
    per_bench = max(len(v) for v in seeds.values())
    per = max(1, min(BATCH_BENCH_SEEDS // per_bench, math.ceil(len(order) / (4 * slots))))
    return [
        [(ev.id, ev.values, s) for ev in order[i : i + per] for s in sorted(seeds[ev.id])]
        for i in range(0, len(order), per)
    ]


def _evaluate(
    store: _Store,
    backend: Any,
    todo: list[tuple[Evaluation, int]],
    label: str,
    log: Callable[[str], None],
) -> int:
    """Evaluate the missing (bench, seed) pairs of ``todo``; return how many were computed.

    Each batch is stored as soon as the backend hands it back (completion order).
    """
    missing = [(ev, s) for ev, s in todo if s not in ev.seeds]
    if not missing:
        return 0
    t0 = time.perf_counter()
    batches = _batches(missing, backend.slots)
    total = len(missing)
    state = {"done": 0, "batches": 0}
    step = max(1, len(batches) // 10)

    def on_result(_i: int, results: list[tuple[str, int, dict[str, Any]]]) -> None:
        items = []
        for bid, seed, rec in results:
            ev = store.benches[bid]
            ev.seeds[seed] = rec
            items.append(
                {
                    "id": bid,
                    "stage": ev.stage,
                    "point": ev.point,
                    "values": ev.values,
                    "seed": seed,
                    "record": rec,
                }
            )
        store.write(items)
        state["done"] += len(items)
        state["batches"] += 1
        if state["batches"] % step == 0 or state["batches"] == len(batches):
            dt = time.perf_counter() - t0
            done = state["done"]
            log(f"{label}: {done}/{total} bench-seeds, {dt:.0f} s ({dt / done:.2f} s each)")

    backend.run(batches, on_result, evaluate_batch)
    return state["done"]


# -- the study ------------------------------------------------------------------------------


@dataclass
class CalibrationResult:
    """What a calibration study found.

    Attributes
    ----------
    study : CalibrationStudy
    benches : list of Evaluation
        Every candidate evaluated, best score first.
    confirmed : list of Evaluation
        Candidates evaluated with all seeds, best first.
    best : Evaluation or None
        The best confirmed bench (by robustly holding findings, then score).
    computed : int
        Bench-seed evaluations computed in this call (0 if everything was stored).
    seconds : dict
        Wall time per stage in this call.
    """

    study: CalibrationStudy
    benches: list[Evaluation]
    confirmed: list[Evaluation]
    best: Evaluation | None
    computed: int
    seconds: dict[str, float]


def _rank(ev: Evaluation, seeds: Sequence[int] | None = None) -> tuple[int, float]:
    """(findings holding robustly, score), over ``seeds`` only if given."""
    from servofunnel.paper.findings import robust

    recs = [ev.seeds[s] for s in sorted(ev.seeds) if seeds is None or s in seeds]
    ok = [r for r in recs if not r.get("error")]
    n_rob = sum(
        bool(recs) and robust(sum(bool(r["holds"].get(f)) for r in ok), len(recs))
        for f in FINDING_IDS
    )
    return (n_rob, score(recs))


def run_calibration(
    study: str | os.PathLike[str] | CalibrationStudy,
    out: str | os.PathLike[str],
    *,
    jobs: int = 2,
    scheduler: str | None = None,
    stream: TextIO | None = None,
) -> CalibrationResult:
    """Run (or resume) a calibration study and write its evaluations under ``out``.

    Parameters
    ----------
    study : str, path or CalibrationStudy
        A study file, a shipped study's name (``"calibration"``), or a loaded study.
    out : str or path
        Output directory; evaluations already in it are reused.
    jobs : int
        Local worker processes (>= 1; 1 runs in this process); ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://HOST:PORT``): the batches run on its
        workers (:class:`servofunnel.studies.backends.DaskBackend`).
    stream : text stream, optional
        Progress lines (default ``sys.stderr``).

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        A bad study file or argument (one line).
    UserError
        A malformed or unreachable scheduler address.
    servofunnel.studies.backends.ClusterError
        The scheduler or a worker was lost (finished batches are kept: run again).
    """
    import cma

    from servofunnel.studies.backends import open_backend

    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise CalibrationError(f"jobs: must be an integer >= 1, got {jobs!r}")
    st = study if isinstance(study, CalibrationStudy) else load_calibration(study)
    stream = sys.stderr if stream is None else stream

    def log(msg: str) -> None:
        print(msg, file=stream, flush=True)

    seconds: dict[str, float] = {}
    computed = 0
    screen_seeds = list(range(st.screen_seeds))
    if scheduler is None and jobs > 1:
        import servofunnel.sim.simulator  # noqa: F401  (inherited by the forked workers)

        load_paper_runs()
    with open_backend(jobs, scheduler) as backend:  # connected before anything is written
        outp = Path(out)
        store = _Store(outp)
        space = st.space
        write_json_atomic(
            {"name": st.name, "path": st.path, "axes": [a.__dict__ for a in space.axes]},
            outp / "study.json",
        )
        # 1. screen
        t0 = time.perf_counter()
        pts = unit_points(st.screen, len(space.axes), st.seed)
        screened = []
        mine: set[str] = set()
        for x in pts:
            point = space.point(x)
            values = space.bench_values(point)
            screened.append(store.add(bench_id(values), "screen", point, values))
            mine.add(screened[-1].id)
        todo = [(ev, s) for ev in screened for s in screen_seeds]
        computed += _evaluate(store, backend, todo, "screen", log)
        seconds["screen"] = time.perf_counter() - t0
        # 2. confirm
        t0 = time.perf_counter()
        # ranked by the screening seeds alone, so a resumed study confirms the same benches
        top = sorted(screened, key=lambda e: _rank(e, screen_seeds), reverse=True)[: st.confirm]
        computed += _evaluate(
            store, backend, [(ev, s) for ev in top for s in range(st.seeds)], "confirm", log
        )
        seconds["confirm"] = time.perf_counter() - t0
        # 3. refine with CMA-ES around the best confirmed bench
        t0 = time.perf_counter()
        if top and st.cma_generations > 0:
            best = max(top, key=_rank)
            cont = [i for i, a in enumerate(space.axes) if not a.discrete]
            x0 = [space.axes[i].coordinate(best.point[space.axes[i].key]) for i in cont]
            es = cma.CMAEvolutionStrategy(
                x0,
                st.cma_sigma,
                {
                    "bounds": [0.0, 1.0],
                    "popsize": st.cma_popsize,
                    "seed": st.seed + 1,
                    "verbose": -9,
                },
            )
            for gen in range(st.cma_generations):
                xs = es.ask()
                cands = []
                for x in xs:
                    point = dict(best.point)
                    for i, xi in zip(cont, x, strict=True):
                        point[space.axes[i].key] = space.axes[i].value(float(xi))
                    values = space.bench_values(point)
                    cands.append(store.add(bench_id(values), "refine", point, values))
                    mine.add(cands[-1].id)
                computed += _evaluate(
                    store,
                    backend,
                    [(ev, s) for ev in cands for s in range(st.seeds)],
                    f"refine {gen + 1}/{st.cma_generations}",
                    log,
                )
                es.tell(xs, [-ev.score for ev in cands])
        seconds["refine"] = time.perf_counter() - t0
    # only this study's candidates (the directory may hold those of a larger variant)
    benches = sorted((store.benches[i] for i in mine), key=lambda e: e.score, reverse=True)
    confirmed = sorted((e for e in benches if len(e.seeds) >= st.seeds), key=_rank, reverse=True)
    return CalibrationResult(
        study=st,
        benches=benches,
        confirmed=confirmed,
        best=confirmed[0] if confirmed else None,
        computed=computed,
        seconds=seconds,
    )


def calibrate(
    study: str,
    out: str | os.PathLike[str],
    *,
    jobs: int = 2,
    scheduler: str | None = None,
    stream: TextIO | None = None,
) -> int:
    """Run (or resume) a calibration study, write its report, print one summary line.

    What ``servofunnel calibrate`` and ``python -m servofunnel.paper.calibration`` do.

    Parameters
    ----------
    study : str
        A study file or a shipped study's name.
    out : str or path
        Output directory (resumed if it holds evaluations).
    jobs : int
        Local worker processes (ignored with ``scheduler``).
    scheduler : str, optional
        A Dask scheduler address.
    stream : text stream, optional
        Progress lines (default ``sys.stderr``).

    Returns
    -------
    int
        0 (errors are raised: :class:`~servofunnel.errors.UserError` for bad input,
        :class:`~servofunnel.studies.backends.ClusterError` for a lost cluster).
    """
    from servofunnel.paper.calibration_report import write_report

    t0 = time.perf_counter()
    res = run_calibration(study, out, jobs=jobs, scheduler=scheduler, stream=stream)
    path = write_report(res, out)
    sec = {k: f"{res.seconds.get(k, 0.0):.0f} s" for k in ("screen", "confirm", "refine")}
    print(
        f"{len(res.benches)} benches, {res.computed} bench-seeds computed in "
        f"{time.perf_counter() - t0:.0f} s (screen {sec['screen']}, confirm "
        f"{sec['confirm']}, refine {sec['refine']}); report: {path}"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m servofunnel.paper.calibration STUDY OUT [--jobs N | --scheduler ADDR]``.

    The same as ``servofunnel calibrate`` (:func:`calibrate`).

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 1 if the cluster was lost, 2 on a user error (one line on stderr).
    """
    import argparse

    from servofunnel.studies.backends import ClusterError

    class _Parser(argparse.ArgumentParser):
        def error(self, message: str) -> None:  # one line, exit 2, no usage dump
            print(f"error: {message}", file=sys.stderr)
            raise SystemExit(2)

    ap = _Parser(prog="python -m servofunnel.paper.calibration")
    ap.add_argument("study", help="study file or shipped name (calibration, calibration_tiny)")
    ap.add_argument("out", help="output directory (resumed if it holds evaluations)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--jobs", type=int, help="local worker processes (default 2)")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="a running Dask scheduler")
    args = ap.parse_args(argv)
    try:
        jobs = 2 if args.jobs is None else args.jobs
        return calibrate(args.study, args.out, jobs=jobs, scheduler=args.scheduler)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ClusterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
