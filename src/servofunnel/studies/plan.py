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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from servofunnel.config.schema import ConfigError, apply_overrides
from servofunnel.experiments.build import load_experiment
from servofunnel.experiments.schema import EXPERIMENT
from servofunnel.studies.schema import Study, overrides_for, unset_paths

__all__ = ["Plan", "RunSpec", "config_value", "expand", "structure_key"]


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


_PARAMETER_PATHS = ("seed", "duration", "name", "description", "group", "transient", "stationary",
                    "reference", "controller.feedforward.f_act", "controller.feedforward.f_fric",
                    "controller.feedforward.model", "controller.feedforward.tol",
                    "controller.feedback.funnel.s", "controller.feedback.funnel.q",
                    "controller.feedback.funnel.c")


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
        seed, duration, reference, funnel and feedforward numbers) and with bench numbers
        reduced to "zero or not". Equal keys mean "probably the same compiled structure";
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


def expand(study: Study, *, check: bool = True) -> Plan:
    """Expand a study into its runs.

    Parameters
    ----------
    study : Study
        A validated study.
    check : bool
        Validate every run's config (default). A grid point whose config is invalid is a
        :class:`ConfigError`; a run made invalid by a random draw is kept with its error
        text (it is recorded as a failed run).

    Returns
    -------
    Plan

    Raises
    ------
    ConfigError
        One line naming the grid point and the field.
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
    value_cols += [d.path for d in study.random]
    if study.repeats > 1:
        value_cols.append("seed")
    label_cols = [ax.name for ax in study.grid if ax.labels]
    draws: dict[int, list[float]] = {}
    for j in samples:
        if j is not None:
            draws[j] = [d.draw(np.random.default_rng([study.seed, i, j]))
                        for i, d in enumerate(study.random)]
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
        for j in samples:
            a2 = dict(assign)
            if j is not None:
                a2.update({d.path: v for d, v in zip(study.random, draws[j], strict=True)})
            for r in repeats:
                a3 = dict(a2)
                if study.repeats > 1:
                    a3["seed"] = int(base_cfg["seed"]) + r
                ov = overrides_for(a3)
                doc = apply_overrides(unset_paths(base_doc, unset), ov, EXPERIMENT)
                rid = run_id(base, unset, fixed_ov + ov)
                error, key, cost = "", "", 0.0
                values = {k: a3.get(k) for k in value_cols}
                if check:
                    try:
                        cfg = load_experiment(doc).config
                    except ConfigError as exc:
                        if j is None:
                            raise ConfigError(f"grid point {', '.join(where)}", str(exc)) from None
                        error = f"invalid config: {exc}"
                    else:
                        values = {k: config_value(cfg, k) for k in value_cols}
                        key, cost = structure_key(cfg), estimate_cost(cfg)
                runs.append(RunSpec(rid, len(runs), doc, values, labels, error, key, cost))
    ids = [r.run_id for r in runs]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise ConfigError("grid", f"two runs are identical (run id {dup}); remove repeated "
                                  "grid values")
    return Plan(study, tuple(runs), tuple(value_cols), tuple(label_cols))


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
