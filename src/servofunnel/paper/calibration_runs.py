"""One candidate bench on a worker: every paper run, every finding; compiled once per structure.

:func:`evaluate_batch` is what a :mod:`servofunnel.studies.backends` backend runs for the
calibration (:mod:`.calibration`): a batch of ``(bench id, values, seed)``. A worker
process keeps one compiled simulator per structure (:func:`_structure`) and paper run,
rebinds it to each new bench (:meth:`servofunnel.sim.simulator.Simulator.rebind`) and runs
every seed of that bench without binding again.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

from servofunnel.errors import UserError
from servofunnel.paper.calibration_space import bench_id
from servofunnel.paper.findings import FB6_RUNS, PAPER_RUNS, evaluate_findings, exit_time
from servofunnel.sim.results import Result

__all__ = ["evaluate_batch", "evaluate_bench", "load_paper_runs", "simulate_paper_runs"]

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
_SIMS: dict[tuple, tuple[Any, str]] = {}
_BENCH: list[Any] = [None, None]  # [bench id, bench] of the last bench built here


def _structure(values: Mapping[str, Any]) -> tuple:
    """What changes a bench's compiled code (batches are ordered by it)."""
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


def load_paper_runs() -> None:
    """Load the paper's experiments and build their controllers in this process.

    Called before local worker processes are forked, they inherit them (and the modules
    the simulations import) instead of each loading them again for every stage.
    """
    from servofunnel.experiments.build import build_controller, experiment_path, load_experiment

    for name in PAPER_RUNS:
        if name not in _CONFIGS:
            _CONFIGS[name] = load_experiment(experiment_path(name)).config
            _CONTROLLERS[name] = build_controller(_CONFIGS[name])


def _run_one(name: str, bench: Any, bid: str, skey: tuple, seed: int) -> Result:
    from servofunnel.sim.simulator import Simulator

    if name not in _CONFIGS:
        load_paper_runs()
    cfg, ctrl = _CONFIGS[name], _CONTROLLERS[name]
    key = (skey, name)
    sim, bound = _SIMS.get(key, (None, None))
    if sim is None or (
        bound != bid and sim.rebind(bench, ctrl, check_plant=False) is not None
    ):
        sim = Simulator(bench, ctrl, cfg["rate"], stop_on_exit=cfg["stop_on_exit"])
    _SIMS[key] = (sim, bid)  # bound to this bench: its other seeds need no rebind
    res = sim.run(cfg["duration"], seed)
    res.meta.update(  # the experiment's windows and name, as the findings read them
        name=name,
        config=cfg,
        transient=list(cfg["transient"]),
        stationary=list(cfg["stationary"]),
    )
    # the simulator's own result, its metrics cached (not copied into a new Result: that
    # copied every signal again, 2 % of a bench-seed)
    res.__class__ = _Run
    return res


def simulate_paper_runs(values: Mapping[str, Any], seed: int = 0) -> dict[str, Result]:
    """Every run of the paper on the bench ``torsional_bench(**values)``.

    The controllers are the shipped experiments' (nominal model, the paper's tunings);
    only the twin differs. Simulators are kept per structure and rebound to new benches
    (not again for another seed of the bench they are bound to).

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

    bid = bench_id(values)
    if _BENCH[0] != bid:
        _BENCH[:] = [None, torsional_bench(**values)]  # raises before it is kept
        _BENCH[0] = bid
    bench = _BENCH[1]
    skey = _structure(values)
    return {n: _run_one(n, bench, bid, skey, seed) for n in PAPER_RUNS}


def evaluate_bench(values: Mapping[str, Any], seed: int) -> dict[str, Any]:
    """Every paper run on one bench with one noise seed, and every finding on them.

    Parameters
    ----------
    values : mapping
        The bench, as ``torsional_bench`` keyword arguments.
    seed : int
        The noise seed (of all 14 runs).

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


def evaluate_batch(batch: Sequence[Sequence[Any]]) -> list[tuple[str, int, dict[str, Any]]]:
    """Evaluate a batch of bench-seeds (the function a studies backend runs on a worker).

    Parameters
    ----------
    batch : sequence of (bench id, values, seed)
        Bench-seeds, the seeds of one bench next to each other (the simulators are bound
        to a bench once for all of them).

    Returns
    -------
    list of (bench id, seed, record)
        ``record`` as :func:`evaluate_bench` returns it, in the order of ``batch``.
    """
    return [(str(bid), int(seed), evaluate_bench(values, int(seed))) for bid, values, seed in batch]
