"""Calibration of the twin to the paper's findings: screen, confirm, refine; resumable.

:func:`run_calibration` runs a calibration study (:mod:`.calibration_space`) in three
stages, every candidate bench running every run of the paper (:data:`.findings.PAPER_RUNS`,
14 runs of 15 s) and every finding F1 ... F14 evaluated on them:

1. **screen**: ``screen`` scrambled Sobol points of the hypothesis space, one noise seed
   each (a cheap first stage: 5 seeds for 2,000 benches would exceed the time budget);
2. **confirm**: the ``confirm`` best of them re-run with all ``seeds`` noise seeds; a
   finding holds *robustly* on a bench if it holds for 4 of 5 seeds
   (:func:`.findings.robust`);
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

**Resumable.** Every finished batch of bench evaluations is written atomically as one
JSON file in ``out/evaluations/`` (:func:`servofunnel.sim.files.write_json_atomic`); a
restarted study reads them and computes only what is missing. The refinement's CMA-ES is
seeded, so it asks for the same candidates again and finds their evaluations stored.

The studies engine (:mod:`servofunnel.studies`) is not used: its store keeps scalar
metrics per run, while the findings need the time series of 14 runs per bench together;
this module runs its own local process pool (``jobs`` workers), each keeping one compiled
simulator per structure and run that it rebinds to every new bench.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from servofunnel.errors import UserError
from servofunnel.paper.calibration_space import (
    FINDING_IDS,
    TIMING_TARGETS,
    CalibrationError,
    CalibrationStudy,
    bench_id,
    load_calibration,
    unit_points,
)
from servofunnel.paper.findings import FB6_RUNS, PAPER_RUNS, evaluate_findings, exit_time
from servofunnel.sim.files import write_json_atomic
from servofunnel.sim.results import Result

__all__ = [
    "FINDING_IDS",
    "TIMING_TARGETS",
    "CalibrationResult",
    "Evaluation",
    "evaluate_bench",
    "run_calibration",
    "score",
    "simulate_paper_runs",
]

TIMING_WIDTH = 0.2
"""Relative width of the timing term's Gaussian (1 s at 5 s, 2 s at 10 s)."""
_KEEP = ("y", "y_ref", "e", "psi", "u")


class _Run(Result):
    """A result whose metrics are computed once (the findings read them many times)."""

    _cached: dict[str, float] | None = None

    def metrics(self) -> dict[str, float]:
        """The paper's metrics (:meth:`Result.metrics`), computed on first use.

        A run that ended before the stationary window has NaN stationary metrics (the
        findings count NaN as worst); the warning about it is not repeated per bench.
        """
        if self._cached is None:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="metrics: the stationary window")
                self._cached = super().metrics()
        return dict(self._cached)


# -- one bench, one seed (in a worker process) ----------------------------------------------

_CONFIGS: dict[str, dict] = {}
_CONTROLLERS: dict[str, Any] = {}
_SIMS: dict[tuple, Any] = {}


def _structure(values: Mapping[str, Any]) -> tuple:
    return (
        float(values.get("rotor_fraction", 0.0)) > 0,
        values.get("encoder", "flywheel"),
        int(values.get("delay", 1)),
        values.get("filter", "first_order"),
        int(values.get("substeps", 4)),
        float(values.get("cog_amplitude", 0.0)) != 0,
        values.get("current_loop_hz") is not None,
        values.get("Fc", 2.0) != 0 or values.get("Fs", 2.0) != 0,
    )


def _run_one(name: str, bench: Any, skey: tuple, seed: int) -> Result:
    from servofunnel.experiments.build import build_controller, experiment_path, load_experiment
    from servofunnel.sim.simulator import Simulator

    if name not in _CONFIGS:
        _CONFIGS[name] = load_experiment(experiment_path(name)).config
        _CONTROLLERS[name] = build_controller(_CONFIGS[name])
    cfg, ctrl = _CONFIGS[name], _CONTROLLERS[name]
    key = (skey, name)
    sim = _SIMS.get(key)
    if sim is None or sim.rebind(bench, ctrl, check_plant=False) is not None:
        sim = Simulator(bench, ctrl, cfg["rate"], stop_on_exit=cfg["stop_on_exit"])
        _SIMS[key] = sim
    res = sim.run(cfg["duration"], seed)
    meta = dict(res.meta)
    meta.update(
        name=name,
        config=cfg,
        transient=list(cfg["transient"]),
        stationary=list(cfg["stationary"]),
    )
    sig = {n: res[n] for n in _KEEP if n in res.names}
    return _Run(res.t, sig, status=res.status, events=list(res.events), meta=meta)


def simulate_paper_runs(values: Mapping[str, Any], seed: int = 0) -> dict[str, Result]:
    """Every run of the paper on the bench ``torsional_bench(**values)``.

    The controllers are the shipped experiments' (nominal model, the paper's tunings);
    only the twin differs. Simulators are kept per structure and rebound to new benches.

    Parameters
    ----------
    values : mapping
        ``torsional_bench`` keyword arguments.
    seed : int
        Noise seed of every run.

    Returns
    -------
    dict of str to Result
        By run name (:data:`.findings.PAPER_RUNS`), with the signals the findings read.
    """
    from servofunnel.sim.bench.presets import torsional_bench

    bench = torsional_bench(**values)
    skey = _structure(values)
    return {n: _run_one(n, bench, skey, seed) for n in PAPER_RUNS}


def evaluate_bench(values: Mapping[str, Any], seed: int) -> dict[str, Any]:
    """Every paper run on one bench with one noise seed, and every finding on them.

    Parameters
    ----------
    values : mapping
        ``torsional_bench`` keyword arguments.
    seed : int
        Noise seed of every run.

    Returns
    -------
    dict
        ``holds`` (finding id -> bool), ``t_exit`` (run -> exit time or None, for the two
        P_fb6 and the two combined runs), ``metrics`` (run -> the paper's four metrics),
        ``error`` (None, or the one-line reason the bench could not be simulated),
        ``seconds``.
    """
    t0 = time.perf_counter()
    try:
        runs = simulate_paper_runs(values, seed)
        found = evaluate_findings(runs)
    except UserError as exc:  # a bench the twin rejects (out of range) is a result
        return {
            "holds": {},
            "t_exit": {},
            "metrics": {},
            "error": f"{type(exc).__name__}: {exc}",
            "seconds": time.perf_counter() - t0,
        }
    watch = (*FB6_RUNS, "combined_P6_1kHz", "combined_P6_2kHz")
    return {
        "holds": {f.id: bool(f.holds) for f in found},
        "t_exit": {n: exit_time(runs[n]) for n in watch},
        "metrics": {n: {k: float(v) for k, v in runs[n].metrics().items()} for n in PAPER_RUNS},
        "error": None,
        "seconds": time.perf_counter() - t0,
    }


def _work(task: tuple[str, dict, int]) -> tuple[str, int, dict]:
    bid, values, seed = task
    return bid, seed, evaluate_bench(values, seed)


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
            import json

            try:
                items = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise CalibrationError(f"{path}: unreadable evaluation batch ({exc})") from None
            for it in items:
                ev = self.add(it["id"], it["stage"], it["point"], it["values"])
                ev.seeds[int(it["seed"])] = it["record"]
            self._n += 1

    def add(self, bid: str, stage: str, point: dict, values: dict) -> Evaluation:
        if bid not in self.benches:
            self.benches[bid] = Evaluation(bid, stage, dict(point), dict(values))
        return self.benches[bid]

    def write(self, items: list[dict[str, Any]]) -> None:
        if items:
            write_json_atomic(items, self.dir / f"batch-{self._n:05d}.json")
            self._n += 1


# -- the pool -------------------------------------------------------------------------------


class _Pool:
    def __init__(self, jobs: int):
        self.jobs = jobs
        self._ex = None
        if jobs > 1:
            methods = mp.get_all_start_methods()
            ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
            self._ex = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx)

    def map(self, tasks: list[tuple[str, dict, int]]):
        if self._ex is None:
            for t in tasks:
                yield _work(t)
        else:
            # chunks keep every worker's compiled simulators in use
            yield from self._ex.map(
                _work, tasks, chunksize=max(1, min(8, len(tasks) // (4 * self.jobs) or 1))
            )

    def close(self) -> None:
        if self._ex is not None:
            self._ex.shutdown(wait=True, cancel_futures=True)


def _evaluate(
    store: _Store,
    pool: _Pool,
    todo: list[tuple[Evaluation, int]],
    label: str,
    log: Callable[[str], None],
    batch: int = 16,
) -> int:
    """Evaluate the missing (bench, seed) pairs of ``todo``; return how many were computed."""
    missing = [(ev, s) for ev, s in todo if s not in ev.seeds]
    if not missing:
        return 0
    t0 = time.perf_counter()
    by_id = {ev.id: ev for ev, _ in missing}
    tasks = [(ev.id, ev.values, s) for ev, s in missing]
    pending: list[dict[str, Any]] = []
    done = 0
    for bid, seed, rec in pool.map(tasks):
        ev = by_id[bid]
        ev.seeds[seed] = rec
        pending.append(
            {
                "id": bid,
                "stage": ev.stage,
                "point": ev.point,
                "values": ev.values,
                "seed": seed,
                "record": rec,
            }
        )
        done += 1
        if len(pending) >= batch:
            store.write(pending)
            pending = []
        if done % max(1, len(tasks) // 10) == 0 or done == len(tasks):
            dt = time.perf_counter() - t0
            log(f"{label}: {done}/{len(tasks)} bench-seeds, {dt:.0f} s ({dt / done:.2f} s each)")
    store.write(pending)
    return done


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


def _rank(ev: Evaluation) -> tuple[int, float]:
    return (sum(ev.robust().values()), ev.score)


def run_calibration(
    study: str | os.PathLike[str] | CalibrationStudy,
    out: str | os.PathLike[str],
    *,
    jobs: int = 2,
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
        Worker processes (>= 1; 1 runs in this process).
    stream : text stream, optional
        Progress lines (default ``sys.stderr``).

    Returns
    -------
    CalibrationResult
    """
    import cma

    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise CalibrationError(f"jobs: must be an integer >= 1, got {jobs!r}")
    st = study if isinstance(study, CalibrationStudy) else load_calibration(study)
    stream = sys.stderr if stream is None else stream

    def log(msg: str) -> None:
        print(msg, file=stream, flush=True)

    outp = Path(out)
    store = _Store(outp)
    space = st.space
    write_json_atomic(
        {"name": st.name, "path": st.path, "axes": [a.__dict__ for a in space.axes]},
        outp / "study.json",
    )
    pool = _Pool(jobs)
    seconds: dict[str, float] = {}
    computed = 0
    try:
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
        computed += _evaluate(store, pool, [(ev, 0) for ev in screened], "screen", log)
        seconds["screen"] = time.perf_counter() - t0
        # 2. confirm
        t0 = time.perf_counter()
        # ranked by the screening seed alone, so a resumed study confirms the same benches
        top = sorted(screened, key=lambda e: score([e.seeds[0]]), reverse=True)[: st.confirm]
        computed += _evaluate(
            store, pool, [(ev, s) for ev in top for s in range(st.seeds)], "confirm", log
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
                    pool,
                    [(ev, s) for ev in cands for s in range(st.seeds)],
                    f"refine {gen + 1}/{st.cma_generations}",
                    log,
                )
                es.tell(xs, [-ev.score for ev in cands])
        seconds["refine"] = time.perf_counter() - t0
    finally:
        pool.close()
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


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m servofunnel.paper.calibration STUDY OUT [--jobs N]``: run and report.

    Returns
    -------
    int
        0 on success, 2 on a user error (one line on stderr).
    """
    import argparse

    from servofunnel.errors import UserError

    ap = argparse.ArgumentParser(prog="python -m servofunnel.paper.calibration")
    ap.add_argument("study", help="study file or shipped name (calibration, calibration_tiny)")
    ap.add_argument("out", help="output directory (resumed if it holds evaluations)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    args = ap.parse_args(argv)
    try:
        t0 = time.perf_counter()
        res = run_calibration(args.study, args.out, jobs=args.jobs)
        from servofunnel.paper.calibration_report import write_report

        path = write_report(res, args.out)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    n = len(res.benches)
    sec = {k: f"{res.seconds.get(k, 0.0):.0f} s" for k in ("screen", "confirm", "refine")}
    sec = {k: f"{res.seconds.get(k, 0.0):.0f} s" for k in ("screen", "confirm", "refine")}
    print(
        f"{n} benches, {res.computed} bench-seeds computed in {time.perf_counter() - t0:.0f} s "
        f"(screen {sec['screen']}, confirm {sec['confirm']}, refine {sec['refine']}); "
        f"report: {path}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
