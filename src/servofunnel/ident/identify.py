"""``identify``: fit the twin's values to recorded runs and write what was found.

The steps (each reported in ``DIR/run.json``):

1. load every record (:mod:`~servofunnel.ident.data`): uniform sampling checked, gaps and
   non-finite rows excluded and listed;
2. resolve the fitted parameters (:mod:`~servofunnel.ident.params`), their initial values
   and bounds from the bench (the preset, updated by a ``[bench]`` table);
3. for every candidate delay, solve the multiple-shooting output-error problem of the
   smooth twin (:mod:`~servofunnel.ident.fit`), warm-started from the first solution; the
   delay with the smallest cost wins;
4. standard errors, correlations and identifiability at the solution;
5. verification: the exact (non-smooth, stick-slip) twin with the estimates replays each
   record's command from rest; its NRMSE is reported next to the smooth fit's; the same on
   every validation record (cross-validation);
6. ``DIR/bench.toml`` (a ``[bench]`` table to paste into an experiment file),
   ``DIR/run.json``, ``DIR/figure.png``, then ``DIR/_COMPLETE``.

NRMSE is ``rms(y - y_sim) / std(y)`` over the valid samples (0: perfect, 1: no better than
the mean).

A result is *flagged* (``status = "flagged"``, the CLI exits with 1) when the solver did
not converge, an estimate sits on a bound, the information matrix is near-singular, or the
exact twin's NRMSE exceeds the smooth fit's by more than 50 % (the smoothing misled the
fit). Bad input raises :class:`~servofunnel.ident.params.IdentError` (one line).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.ident.data import Record, load_record, replay, segments
from servofunnel.ident.fit import Problem
from servofunnel.ident.params import IdentError, ParamSpec, bench_key, parse_params
from servofunnel.sim.bench.presets import TORSIONAL_DEFAULTS, torsional_bench

__all__ = ["Identification", "bench_values", "identify", "nrmse"]


@dataclass
class Identification:
    """What :func:`identify` found.

    Attributes
    ----------
    status : str
        ``"ok"`` or ``"flagged"``.
    flags : list of str
        Why it is flagged (empty when ok).
    estimates : dict
        Fitted canonical name -> value (``delay`` as an int).
    std_error : dict
        Standard errors (Gauss-Newton); ``delay`` has none (enumerated).
    correlation : dict
        Correlation matrix of the continuous estimates, as nested dicts.
    bench : dict
        The identified ``[bench]`` values (fitted and fixed).
    nrmse : dict
        Per fitting record: ``{"smooth": ..., "exact": ...}``.
    cross_validation : dict
        Per validation record: ``{"exact": ...}``.
    info : dict
        Everything else written to ``run.json``.
    """

    status: str
    flags: list[str]
    estimates: dict[str, float]
    std_error: dict[str, float]
    correlation: dict[str, dict[str, float]]
    bench: dict[str, Any]
    nrmse: dict[str, dict[str, float]]
    cross_validation: dict[str, dict[str, float]]
    info: dict[str, Any] = field(default_factory=dict)


def nrmse(y: np.ndarray, y_sim: np.ndarray) -> float:
    """``rms(y - y_sim) / std(y)`` over the samples where both are finite.

    Parameters
    ----------
    y : numpy.ndarray
        Measured output, shape ``(N,)``.
    y_sim : numpy.ndarray
        Simulated output on the same samples, shape ``(N,)``.

    Returns
    -------
    float
        The normalised RMS error (the RMS itself when ``std(y) == 0``); NaN when fewer
        than two samples are finite in both.
    """
    ok = np.isfinite(y) & np.isfinite(y_sim)
    if ok.sum() < 2:
        return math.nan
    s = float(np.std(y[ok]))
    return float(np.sqrt(np.mean((y[ok] - y_sim[ok]) ** 2)) / (s if s > 0 else 1.0))


def bench_values(bench: dict[str, Any] | str | Path | None) -> dict[str, Any]:
    """The ``[bench]`` values: the preset's, updated by ``bench``.

    Parameters
    ----------
    bench : dict, path or None
        ``[bench]`` keys, or a TOML file with a ``[bench]`` table (an experiment file or
        a ``bench.toml`` written by :func:`identify`).

    Raises
    ------
    IdentError
        On an unknown key or an unreadable file.
    """
    vals: dict[str, Any] = {k: v[0] for k, v in TORSIONAL_DEFAULTS.items()}
    vals["Fs"] = None  # follows Fc unless given
    if bench is None:
        return vals
    if not isinstance(bench, dict):
        from servofunnel.config.schema import ConfigError, load_toml

        p = Path(bench)
        if not p.is_file():
            raise IdentError(f"--bench: no such file {p}")
        try:
            doc = load_toml(p)
        except ConfigError as exc:
            raise IdentError(f"--bench {p}: {exc}") from None
        if "bench" not in doc:
            raise IdentError(f"--bench {p}: no [bench] table")
        bench = dict(doc["bench"])
    from servofunnel.config.schema import ConfigError, validate
    from servofunnel.experiments.schema import EXPERIMENT

    given = dict(bench)
    if given.get("preset", "torsional") != "torsional":
        raise IdentError(
            f"--bench: preset must be 'torsional' (the twin identify fits), got {given['preset']!r}"
        )
    try:  # the experiment schema's [bench]: types and ranges, one line naming the key
        checked = validate(EXPERIMENT.fields["bench"], given, "bench")
    except ConfigError as exc:
        raise IdentError(f"--bench: {exc}") from None
    unknown = sorted(set(given) - set(TORSIONAL_DEFAULTS) - {"preset"})
    if unknown:
        raise IdentError(
            f"--bench: unknown key(s) {', '.join(unknown)}; known: {', '.join(TORSIONAL_DEFAULTS)}"
        )
    bench = {k: checked[k] for k in given if k != "preset"}
    vals.update(bench)
    if vals.get("lag") == 0:
        vals["lag"] = None
    return vals


def _twin(values: dict[str, Any], *, measurement_errors: bool = False):
    """The exact twin of ``values``; without noise and quantisation unless asked.

    Noise and the encoder's quantisation are measurement errors no twin can predict (the
    quantisation error of a twin with slightly different values is a different sequence),
    so the verification compares the measurement with the error-free twin.
    """
    kw = {k: v for k, v in values.items() if v is not None or k == "lag"}
    if kw.get("Fs") is None:
        kw.pop("Fs", None)
    if not measurement_errors:
        kw["noise_std"] = 0.0
        if kw.get("sensor", "encoder") == "encoder":
            kw["counts_per_rev"] = 1e12
    return torsional_bench(**kw)


def identify(
    runs: list[str | Path | Record],
    params: str | list[str],
    *,
    validate: list[str | Path | Record] = (),
    bench: dict[str, Any] | str | Path | None = None,
    init: dict[str, float] | None = None,
    bounds: dict[str, tuple[float, float]] | None = None,
    columns: dict[str, str] | None = None,
    interval: int = 200,
    smoothing: float | tuple[float, ...] = (0.01, 0.002),
    substeps: int | None = 2,
    hessian: str = "limited-memory",
    out: str | Path | None = None,
    figure: bool = True,
) -> Identification:
    """Fit the twin's parameters to recorded runs (see the module docstring).

    Parameters
    ----------
    runs : list
        Run directories, table files (CSV, .mat, Parquet) or :class:`Record` objects.
    params : str or list of str
        The fitted parameters by name (:data:`~servofunnel.ident.params.PARAMETERS`).
    validate : list, optional
        Records not used for fitting, for the cross-validation.
    bench : dict, path or None
        The bench's known values (``[bench]`` keys or a TOML file with ``[bench]``):
        every value not fitted, and the initial values of the fitted ones (default: the
        preset's).
    init, bounds : dict, optional
        Initial values and ``(lower, upper)`` bounds by parameter name.
    columns : dict, optional
        Column names of table files (roles ``t``, ``u``, ``y``).
    interval : int
        Samples per shooting interval (>= 10).
    smoothing : float or tuple of float
        ``eps`` of the smoothed friction ``tanh(v / eps)`` in rad/s (> 0), or a decreasing
        sequence: the delays are enumerated with the first, then the best delay is refined
        with each following one (warm-started), which removes most of the smoothing's bias.
    substeps : int or None
        Runge-Kutta substeps of the smooth twin for the first ``eps`` (None: the bench's);
        later stages use at least 4 x (first eps / eps) / ... enough substeps for the
        stiffer friction (``h Fc / (eps I1) <= 1.4``).
    hessian : {"limited-memory", "exact", "gauss-newton"}
        IPOPT's Hessian: quasi-Newton from the exact gradients (default, fastest as
        measured), CasADi's exact Hessian, or Gauss-Newton.
    out : str or pathlib.Path, optional
        Directory for ``run.json``, ``bench.toml`` and ``figure.png``.
    figure : bool
        Draw the figure (with ``out``).

    Returns
    -------
    Identification

    Raises
    ------
    IdentError
        For bad input (one line naming it).
    """
    t_start = time.perf_counter()
    if isinstance(interval, bool) or not isinstance(interval, int) or interval < 10:
        raise IdentError(f"--interval: must be an integer >= 10 samples, got {interval!r}")
    eps_list = (smoothing,) if isinstance(smoothing, int | float) else tuple(smoothing)
    if not eps_list or not all(
        isinstance(e, int | float) and math.isfinite(e) and e > 0 for e in eps_list
    ):
        raise IdentError(f"--smoothing: must be values > 0 rad/s, got {smoothing!r}")
    if hessian not in ("limited-memory", "exact", "gauss-newton"):
        raise IdentError(
            f"--hessian: must be limited-memory, exact or gauss-newton, got {hessian!r}"
        )
    if not runs:
        raise IdentError("identify: give at least one run to fit")
    values = bench_values(bench)
    specs = parse_params(params, values, init, bounds)
    recs = [r if isinstance(r, Record) else load_record(r, columns) for r in runs]
    vrecs = [r if isinstance(r, Record) else load_record(r, columns) for r in validate]
    dt = recs[0].dt
    for r in recs[1:] + vrecs:
        if abs(r.dt - dt) > 1e-9 * dt:
            raise IdentError(
                f"{r.source or r.name}: sampling period {r.dt:.9g} s differs from "
                f"{dt:.9g} s of {recs[0].source or recs[0].name} (fit runs of one rate)"
            )
    cont = [s for s in specs if not s.integer]
    dspec = next((s for s in specs if s.integer), None)
    if dspec is None:
        delays = [int(values["delay"])]
    else:
        delays = list(range(int(dspec.lower), int(dspec.upper) + 1))
    if not cont:
        raise IdentError("--params: name at least one continuous parameter besides delay")
    notes = [f"{r.name}: {n}" for r in recs + vrecs for n in r.notes]
    segs = []
    for r in recs:
        ss, sn = segments(r, max(delays), max(2 * interval // 10, 20))
        notes += sn
        if not ss:
            raise IdentError(f"{r.source or r.name}: no valid stretch of samples to fit")
        segs.append(ss)
    t_build = time.perf_counter()

    def build(eps: float, ns: int | None) -> Problem:
        try:
            return Problem(
                recs,
                segs,
                cont,
                values,
                interval=interval,
                smoothing=eps,
                substeps=ns,
                hessian=hessian,
            )
        except Exception as exc:  # a structural value the twin cannot use (e.g. the filter)
            if type(exc).__name__ == "BenchError":
                raise IdentError(f"--bench: {exc}") from None
            raise

    problem = build(eps_list[0], substeps)
    t_build = time.perf_counter() - t_build
    d_first = int(values["delay"]) if int(values["delay"]) in delays else delays[0]
    if dspec is not None:
        d_first = int(dspec.init)
    first = problem.solve(d_first)
    outcomes = {d_first: first}
    for d in delays:
        if d not in outcomes:
            start = np.array([first.values[s.name] for s in cont])
            start = np.clip(start, [s.lower for s in cont], [s.upper for s in cont])
            outcomes[d] = problem.solve(d, start, first.x_nodes)
    ok = [o for o in outcomes.values() if o.success] or list(outcomes.values())
    best = min(ok, key=lambda o: o.cost)
    stages = [{"smoothing": eps_list[0], "substeps": problem.model.substeps, "cost": best.cost}]
    for eps in eps_list[1:]:
        # refine at the best delay with a sharper friction; enough substeps for its stiffness
        inertia = min(values["I1"], best.values.get("I1", values["I1"]))
        stiff = max(values["Fc"], best.values.get("friction.Fc", 0.0)) / (eps * inertia)
        ns = max(problem.model.substeps, math.ceil(dt * stiff / 1.4))
        problem = build(eps, ns)
        start = np.array([best.values[s.name] for s in cont])
        refined = problem.solve(best.delay, start, best.x_nodes)
        refined.notes.append(f"refined with smoothing {eps}")
        stages.append(
            {
                "smoothing": eps,
                "substeps": ns,
                "cost": refined.cost,
                "status": refined.status,
                "iterations": refined.iterations,
            }
        )
        if refined.success:
            best = refined
    stats = problem.statistics(best)
    flags = []
    if not best.success:
        flags.append(f"solver did not converge: {best.status} after {best.iterations} iterations")
    for s in cont:
        v = best.values[s.name]
        tol = 1e-6 * max(abs(s.upper - s.lower), 1e-12)
        if v - s.lower <= tol or s.upper - v <= tol:
            flags.append(f"{s.name} = {v:.6g} is on a bound [{s.lower:g}, {s.upper:g}]")
    if dspec is not None and len(delays) > 1 and best.delay in (delays[0], delays[-1]):
        if not (best.delay == 0 and delays[0] == 0):
            flags.append(f"delay = {best.delay} is at the end of the enumerated range {delays}")
    for w in stats["near_singular"]:
        flags.append(
            "near-singular information matrix (relative eigenvalue "
            f"{w['relative_eigenvalue']:.2g}): not identifiable together from "
            f"{', '.join(r.name for r in recs)}: {', '.join(w['parameters'])}"
        )
    est_values = dict(values)
    for s in cont:
        est_values[bench_key(s.name)] = best.values[s.name]
    est_values["delay"] = best.delay
    twin = _twin(est_values)
    fit_err: dict[str, dict[str, float]] = {}
    sims = {}
    for r, rseg in zip(recs, stats.pop("per_record")):
        ys = replay(twin, r)
        sims[r.name] = ys
        mask = np.zeros(r.n, bool)
        for a, b in segs[recs.index(r)]:
            mask[a:b] = True
        ysel = np.where(mask, r.y, np.nan)
        fit_err[r.name] = {"smooth": rseg, "exact": nrmse(ysel, ys)}
        if fit_err[r.name]["exact"] > 1.5 * rseg + 0.01:
            flags.append(
                f"{r.name}: the exact twin's NRMSE {fit_err[r.name]['exact']:.4g} exceeds the "
                f"smooth fit's {rseg:.4g} by more than 50 % (friction smoothing too coarse?)"
            )
    cross = {}
    for r in recs + vrecs:
        if not np.all(np.isfinite(r.u[:-1])):  # (an rt log lacks only the last command)
            notes.append(
                f"{r.name}: the exact twin replays excluded commands as 0, so its NRMSE after "
                "the first excluded row compares against a twin that drifted from the bench"
            )
    for r in vrecs:
        ys = replay(twin, r)
        sims[r.name] = ys
        cross[r.name] = {"exact": nrmse(r.y, ys)}
    estimates: dict[str, float] = {s.name: best.values[s.name] for s in cont}
    if dspec is not None:
        estimates["delay"] = best.delay
    status = "flagged" if flags else "ok"
    info = {
        "kind": "identification",
        "status": status,
        "flags": flags,
        "fitted_to": [_describe(r) for r in recs],
        "validated_on": [_describe(r) for r in vrecs],
        "notes": notes,
        "parameters": [
            {"name": s.name, "init": s.init, "lower": s.lower, "upper": s.upper} for s in specs
        ],
        "estimates": estimates,
        "std_error": stats["std_error"],
        "correlation": stats["correlation"],
        "identifiability": {
            "condition": stats["condition"],
            "relative_eigenvalues": stats["relative_eigenvalues"],
            "near_singular": stats["near_singular"],
        },
        "delay_costs": {str(d): o.cost for d, o in sorted(outcomes.items())},
        "nrmse": fit_err,
        "cross_validation": cross,
        "residual_std": stats["residual_std"],
        "solver": {
            "method": "multiple shooting, IPOPT",
            "hessian": hessian,
            "interval": interval,
            "intervals": problem.J,
            "stages": stages,
            "status": best.status,
            "iterations": {str(d): o.iterations for d, o in sorted(outcomes.items())},
            "build_s": t_build,
            "solve_s": {str(d): o.wall for d, o in sorted(outcomes.items())},
        },
        "bench": est_values,
        "wall_time": time.perf_counter() - t_start,
    }
    result = Identification(
        status=status,
        flags=flags,
        estimates=estimates,
        std_error=stats["std_error"],
        correlation=stats["correlation"],
        bench=est_values,
        nrmse=fit_err,
        cross_validation=cross,
        info=info,
    )
    if out is not None:
        from servofunnel.ident.report import write_identification

        write_identification(result, recs + vrecs, sims, out, figure=figure)
    return result


def _describe(r: Record) -> dict[str, Any]:
    return {"name": r.name, "source": r.source, "samples": r.n, "dt": r.dt, "notes": r.notes}


def specs_of(info: dict[str, Any]) -> list[ParamSpec]:
    """The fitted parameters recorded in a ``run.json`` (for tools reading it back)."""
    return [ParamSpec(p["name"], p["init"], p["lower"], p["upper"]) for p in info["parameters"]]
