"""Expanding a study's axes into runs with stable run ids.

Every run is the base experiment document with, in this order, the study's fixed
``set`` overrides, the ``unset`` paths of its grid cases, and its own assignments (grid
points, Monte-Carlo draws, the noise seed). Its **run id** is a hash of exactly that: the
base document and the ordered list of removals and overrides. The same study (or a grown
one: more grid values, more samples, more repeats) gives the same ids for the same runs,
which is what resume relies on.

Monte-Carlo draw ``j`` of random axis ``i`` uses its own generator
``numpy.random.default_rng([seed, i, j])``, so draws do not change when ``samples`` grows.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from servofunnel.config.schema import ConfigError, apply_overrides
from servofunnel.experiments.build import load_experiment
from servofunnel.experiments.schema import EXPERIMENT
from servofunnel.studies.schema import Study, overrides_for, unset_paths

__all__ = ["Plan", "RunSpec", "batches", "config_value", "expand", "plan_configs", "structure_key"]


@dataclass(frozen=True)
class RunSpec:
    """One run of a study.

    Attributes
    ----------
    run_id : str
        16 hex digits, a hash of the base document and the run's removals and overrides.
    index : int
        Position in the plan (grid-major, then sample, then repeat).
    doc : dict
        The experiment document of the run (base with every override applied; not yet
        validated).
    values : dict
        ``{dotted path: value}`` of every varied path (``None`` where the run's config has
        no such field, e.g. a feedforward gain in a feedback-only case).
    labels : dict
        ``{axis name: label}`` of the labelled grid axes.
    error : str
        Non-empty if the run's config is invalid (only possible with random draws; the
        run is recorded as failed with this text).
    key : str
        Structure key: runs with equal keys share compiled kernels and built simulators
        (see :func:`structure_key`).
    cost : float
        Estimated compute time in s (for batching).
    """

    run_id: str
    index: int
    doc: dict[str, Any]
    values: dict[str, Any]
    labels: dict[str, str]
    error: str = ""
    key: str = ""
    cost: float = 0.0


@dataclass(frozen=True)
class Plan:
    """All runs of a study.

    Attributes
    ----------
    study : Study
        The study.
    runs : tuple of RunSpec
        Every run, in plan order.
    value_columns : tuple of str
        The varied paths (one results column each).
    label_columns : tuple of str
        The labelled axes (one results column each).
    """

    study: Study
    runs: tuple[RunSpec, ...]
    value_columns: tuple[str, ...]
    label_columns: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.runs)

    @property
    def ids(self) -> list[str]:
        """The run ids in plan order."""
        return [r.run_id for r in self.runs]


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True, default=str)


def run_id(base: Mapping[str, Any], unset: Sequence[str], overrides: Sequence[str]) -> str:
    """The run id of a base document plus removals and overrides.

    Parameters
    ----------
    base : mapping
        The base experiment document.
    unset : sequence of str
        Removed dotted paths, in order.
    overrides : sequence of str
        ``path=literal`` overrides, in order.

    Returns
    -------
    str
        16 hex digits (64 bits of SHA-256).
    """
    text = _canonical({"base": base, "unset": list(unset), "set": list(overrides)})
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def config_value(cfg: Mapping[str, Any], path: str) -> Any:
    """The value at a dotted path of a resolved config (``None`` if absent).

    Parameters
    ----------
    cfg : mapping
        A resolved experiment config.
    path : str
        Dotted path.

    Returns
    -------
    object
    """
    node: Any = cfg
    for seg in path.split("."):
        if not isinstance(node, Mapping) or seg not in node:
            return None
        node = node[seg]
    return node


_PARAMETER_PATHS = ("seed", "duration", "rate", "name", "description", "group", "transient",
                    "stationary", "reference", "controller.feedforward.f_act",
                    "controller.feedforward.f_fric", "controller.feedforward.model",
                    "controller.feedforward.tol", "controller.feedback.funnel.s",
                    "controller.feedback.funnel.q", "controller.feedback.funnel.c")


def structure_key(cfg: Mapping[str, Any]) -> str:
    """A key grouping runs that can share a built simulator.

    Parameters
    ----------
    cfg : mapping
        A resolved experiment config.

    Returns
    -------
    str
        Hash of the config without the values that enter a run only as numbers (noise
        seed, duration, sampling rate, reference, funnel and feedforward numbers) and with
        bench numbers reduced to "zero or not". The rate is a number of the compiled
        sample map (its period is an entry of ``P``); what depends on it structurally is
        given in samples or counts (``bench.delay``, ``bench.substeps``) and stays in the
        key. Equal keys mean "probably the same compiled structure";
        the executor verifies it (see :mod:`servofunnel.studies.execute`).
    """
    c = json.loads(json.dumps(cfg))
    for path in _PARAMETER_PATHS:
        *head, last = path.split(".")
        node: Any = c
        for seg in head:
            node = node.get(seg) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(last, None)
    c["bench"] = {k: (v == 0 if isinstance(v, float) else v) for k, v in c["bench"].items()}
    return hashlib.sha256(_canonical(c).encode()).hexdigest()[:12]


def estimate_cost(cfg: Mapping[str, Any]) -> float:
    """Rough compute time of one run in s on one core (used for batch sizing only).

    Parameters
    ----------
    cfg : mapping
        A resolved experiment config.

    Returns
    -------
    float
    """
    samples = cfg["duration"] * cfg["rate"]
    per_sample = 0.6e-6 * (1 + cfg["bench"]["substeps"])
    ffw = cfg["controller"]["feedforward"]
    if ffw is not None:
        per_sample += 1.0e-6
    return 0.01 + samples * per_sample


def _literal_fast(v: Any) -> str:
    """The override literal of a value, as :func:`~servofunnel.studies.schema.overrides_for`
    writes it (floats and ints without the TOML writer; a test checks they agree)."""
    if type(v) is float and math.isfinite(v):
        return repr(v)
    if type(v) is int:
        return str(v)
    return overrides_for({"v": v})[0][2:]


def _set_path(doc: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    """A copy of ``doc`` with ``path`` set; only the dicts along the path are copied."""
    head, _, rest = path.partition(".")
    out = dict(doc)
    if rest:
        sub = out.get(head)
        out[head] = _set_path(sub if isinstance(sub, dict) else {}, rest, value)
    else:
        out[head] = value
    return out


_COST_PATHS = ("duration", "rate", "bench.substeps")


def _key_parts(cfg: dict[str, Any], paths: Sequence[str]) -> list[tuple[str, str]]:
    """For each drawn path: how a value enters the structure key (``""``: not at all,
    ``"zero"``: only whether it is 0, ``"value"``: the value itself)."""
    out = []
    for p in paths:
        k1, k2, k0 = (structure_key(_set_path(cfg, p, v)) for v in (1.25, 2.5, 0.0))
        out.append((p, "value" if k1 != k2 else ("zero" if k0 != k1 else "")))
    return out


def _run_key(base_key: str, parts: list[tuple[str, str]], drawn: Mapping[str, Any]) -> str:
    extra = [(p, drawn[p] if how == "value" else drawn[p] == 0) for p, how in parts if how]
    if not extra:
        return base_key
    return hashlib.sha256(_canonical([base_key, extra]).encode()).hexdigest()[:12]


def expand(study: Study, *, check: bool = True) -> Plan:
    """Expand a study into its runs.

    Parameters
    ----------
    study : Study
        A validated study.
    check : bool
        Validate the configs (default). A grid point whose config is invalid is a
        :class:`ConfigError`. With random axes, each grid point is validated with its
        first draw; a draw that makes a run invalid is recorded as a failed run with
        its error text (by the planner if the grid point fails with its first draw too,
        else by the worker, which validates every run in full).

    Returns
    -------
    Plan

    Raises
    ------
    ConfigError
        One line naming the grid point and the field.

    Notes
    -----
    A grid point's document and config are built once and shared by its draws and
    seeds (each run's document copies only the dicts along its drawn paths), and run ids
    are hashed from a precomputed prefix, so planning costs a few microseconds per run
    (100k runs in about a second; see ``benchmarks/bench_studies.py``).
    """
    base = study.base
    fixed_ov = overrides_for(study.fixed)
    base_doc = apply_overrides(base, fixed_ov, EXPERIMENT)
    base_cfg = load_experiment(base_doc).config
    grid_points = [range(len(ax.points)) for ax in study.grid]
    samples = list(range(study.samples)) if study.random else [None]
    repeats = list(range(study.repeats))
    value_cols: list[str] = []
    for ax in study.grid:
        for pt in ax.points:
            for k in pt:
                if k not in value_cols:
                    value_cols.append(k)
    rand_paths = [d.path for d in study.random]
    value_cols += rand_paths
    seeded = study.repeats > 1
    if seeded:
        value_cols.append("seed")
    label_cols = [ax.name for ax in study.grid if ax.labels]
    draws: dict[Any, dict[str, Any]] = {None: {}}
    for j in samples:
        if j is not None:
            draws[j] = {d.path: d.draw(np.random.default_rng([study.seed, i, j]))
                        for i, d in enumerate(study.random)}
    draw_lits = {j: [f"{p}={_literal_fast(v)}" for p, v in d.items()] for j, d in draws.items()}
    seeds = {r: int(base_cfg["seed"]) + r for r in repeats}
    seed_lits = {r: [f"seed={seeds[r]}"] if seeded else [] for r in repeats}
    prefix = '{"base":' + _canonical(base) + ',"set":'
    runs: list[RunSpec] = []
    for combo in itertools.product(*grid_points):
        unset: list[str] = []
        assign: dict[str, Any] = {}
        labels: dict[str, str] = {}
        where = []
        for ax, j in zip(study.grid, combo, strict=True):
            unset += list(ax.unsets[j])
            assign.update(ax.points[j])
            if ax.labels:
                labels[ax.name] = ax.labels[j]
            pt = ax.points[j]
            shown = ax.labels[j] if ax.labels else (
                next(iter(pt.values())) if len(pt) == 1 else f"#{j}")
            where.append(f"{ax.name}={shown}")
        point_ov = overrides_for(assign)
        head = fixed_ov + point_ov
        tail = ',"unset":' + _canonical(list(unset)) + "}"
        point_doc = apply_overrides(unset_paths(base_doc, unset), point_ov, EXPERIMENT)
        tmpl = point_doc
        if study.random:
            tmpl = apply_overrides(point_doc, draw_lits[samples[0]], EXPERIMENT)
        cfg: dict[str, Any] | None = None
        if check:
            try:
                cfg = load_experiment(_set_path(tmpl, "seed", seeds[0]) if seeded
                                      else tmpl).config
            except ConfigError as exc:
                if not study.random:
                    raise ConfigError(f"grid point {', '.join(where)}", str(exc)) from None
                runs += _expand_point_slowly(study, base, base_doc, unset, assign, labels,
                                             fixed_ov, samples, draws, seeds, value_cols,
                                             len(runs))
                continue
        key, cost, parts = "", 0.0, []
        point_vals = {k: (config_value(cfg, k) if cfg is not None else assign.get(k))
                      for k in value_cols}
        if cfg is not None:
            key, cost = structure_key(cfg), estimate_cost(cfg)
            parts = _key_parts(cfg, rand_paths)
        vary_cost = cfg is not None and any(p in _COST_PATHS for p in rand_paths)
        for j in samples:
            drawn = draws[j]
            doc_j = tmpl
            for p, v in drawn.items():
                doc_j = _set_path(doc_j, p, v)
            key_j = _run_key(key, parts, drawn) if cfg is not None else ""
            cost_j = cost
            if vary_cost:
                c = cfg
                for p in _COST_PATHS:
                    if p in drawn:
                        c = _set_path(c, p, drawn[p])
                cost_j = estimate_cost(c)
            for r in repeats:
                doc = _set_path(doc_j, "seed", seeds[r]) if seeded else doc_j
                text = prefix + json.dumps(head + draw_lits[j] + seed_lits[r],
                                           separators=(",", ":")) + tail
                rid = hashlib.sha256(text.encode()).hexdigest()[:16]
                values = dict(point_vals)
                values.update(drawn)
                if seeded:
                    values["seed"] = seeds[r]
                runs.append(RunSpec(rid, len(runs), doc, values, labels, "", key_j, cost_j))
    ids = [r.run_id for r in runs]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise ConfigError("grid", f"two runs are identical (run id {dup}); remove repeated "
                                  "grid values")
    return Plan(study, tuple(runs), tuple(value_cols), tuple(label_cols))


def _expand_point_slowly(study: Study, base: dict, base_doc: dict, unset: list[str],
                         assign: dict[str, Any], labels: dict[str, str], fixed_ov: list[str],
                         samples: list, draws: dict, seeds: dict[int, int],
                         value_cols: list[str], start: int) -> list[RunSpec]:
    """Every run of one grid point validated on its own (a point invalid with its first
    draw: which of its draws are valid is decided run by run)."""
    out = []
    for j in samples:
        for r in range(study.repeats):
            a3 = {**assign, **draws[j]}
            if study.repeats > 1:
                a3["seed"] = seeds[r]
            ov = overrides_for(a3)
            doc = apply_overrides(unset_paths(base_doc, unset), ov, EXPERIMENT)
            rid = run_id(base, unset, fixed_ov + ov)
            values = {k: a3.get(k) for k in value_cols}
            error, key, cost = "", "", 0.0
            try:
                cfg = load_experiment(doc).config
            except ConfigError as exc:
                error = f"invalid config: {exc}"
            else:
                values = {k: config_value(cfg, k) for k in value_cols}
                key, cost = structure_key(cfg), estimate_cost(cfg)
            out.append(RunSpec(rid, start + len(out), doc, values, labels, error, key, cost))
    return out


def _without_none(doc: dict[str, Any]) -> dict[str, Any]:
    """A resolved config as a document: TOML has no null, an absent key is its default."""
    return {k: _without_none(v) if isinstance(v, dict) else v for k, v in doc.items()
            if v is not None}


def plan_configs(configs: Sequence[Mapping[str, Any]], *,
                 values: Sequence[Mapping[str, Any]] | None = None,
                 ids: Sequence[str] | None = None, name: str = "configs",
                 description: str = "") -> Plan:
    """A plan of one run per experiment config (for :func:`.execute.run_configs`).

    Parameters
    ----------
    configs : sequence of mapping
        Resolved experiment configs or experiment documents (validated here; an invalid
        one becomes a run recorded with status ``invalid``). Keys whose value is
        ``None`` are left out (an absent optional field or table).
    values : sequence of mapping, optional
        Per run, extra result columns.
    ids : sequence of str, optional
        Per run, a unique id (default: a hash of the config).
    name, description : str
        The plan's name and description (stored in the manifest).

    Returns
    -------
    Plan

    Raises
    ------
    UserError
        If ``values``/``ids`` do not have one entry per config, or ids repeat.
    """
    from servofunnel.errors import UserError

    n = len(configs)
    for what, seq in (("values", values), ("ids", ids)):
        if seq is not None and len(seq) != n:
            raise UserError(f"{what}: expected one entry per config ({n}), got {len(seq)}")
    cols: list[str] = []
    for v in values or ():
        cols += [k for k in v if k not in cols]
    runs = []
    for i, c in enumerate(configs):
        doc = _without_none(json.loads(json.dumps(dict(c))))
        rid = str(ids[i]) if ids is not None else hashlib.sha256(
            _canonical(doc).encode()).hexdigest()[:16]
        error, key, cost = "", "", 0.0
        try:
            cfg = load_experiment(doc).config
        except ConfigError as exc:
            error = f"invalid config: {exc}"
        else:
            key, cost = structure_key(cfg), estimate_cost(cfg)
        vals = {k: (values[i].get(k) if values is not None else None) for k in cols}
        runs.append(RunSpec(rid, i, doc, vals, {}, error, key, cost))
    seen: set[str] = set()
    for r in runs:
        if r.run_id in seen:
            what = "ids" if ids is not None else "configs"
            raise UserError(f"{what}: run {r.run_id} appears twice (each run must be unique)")
        seen.add(r.run_id)
    study = Study(name=name, description=description, base={}, base_label="<configs>",
                  fixed={}, grid=(), random=(), samples=0, repeats=1, seed=0, batch_size=0)
    return Plan(study, tuple(runs), tuple(cols), ())


def batches(runs: Sequence[RunSpec], *, workers: int, batch_size: int = 0,
            target_seconds: float = 2.0) -> list[list[RunSpec]]:
    """Cut runs into batches: same-structure runs together, about ``target_seconds`` each.

    Parameters
    ----------
    runs : sequence of RunSpec
        The runs to compute.
    workers : int
        Worker processes: batches aim at no more than 1/3 of a worker's share of the
        total cost, so the last batches do not leave workers idle for long.
    batch_size : int
        Fixed runs per batch (0: automatic from the runs' estimated cost).
    target_seconds : float
        Aimed estimated compute time of one batch (automatic sizing; batches are cut by
        accumulated cost, preferably where the structure key changes). Scheduling a batch
        costs about 1-50 ms (local pool .. Dask), so 2 s keeps the overhead far below 10 %.

    Returns
    -------
    list of list of RunSpec
    """
    if not runs:
        return []
    order = sorted(runs, key=lambda r: (r.key, r.index))
    out: list[list[RunSpec]] = []
    cur: list[RunSpec] = []
    if batch_size > 0:
        for r in order:
            if len(cur) >= batch_size:
                out.append(cur)
                cur = []
            cur.append(r)
        return [*out, cur]
    total = sum(max(r.cost, 1e-3) for r in runs)
    target = min(target_seconds, total / (3 * max(1, workers)))
    acc = 0.0
    for r in order:
        if cur and (acc >= target or (r.key != cur[-1].key and acc >= target / 2)):
            out.append(cur)
            cur, acc = [], 0.0
        cur.append(r)
        acc += max(r.cost, 1e-3)
    if cur:
        out.append(cur)
    return out
