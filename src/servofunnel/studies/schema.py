"""The study file: a base experiment plus axes, expanded into many runs.

.. code-block:: toml

    name = "funnel_vs_rate"
    description = "feedback only: funnel set x sampling rate"
    base = "fb_P1_2kHz"          # shipped experiment, a path (relative to this file), or a table
    set = { duration = 3.0 }     # fixed overrides of the base (dotted keys)
    repeats = 2                  # noise seeds per point: seed = base seed + 0 .. repeats-1

    [[grid]]                     # one path, one value per point
    path = "rate"
    values = [500.0, 1000.0, 2000.0]

    [[grid]]                     # several paths set together (zipped), with labels
    name = "funnel"
    paths = ["controller.feedback.funnel.s", "controller.feedback.funnel.c"]
    values = [[5.0, 0.3], [1.0, 0.5]]
    labels = ["P_fb1", "P_fb2"]

    [[grid]]                     # labelled cases: overrides and removed optional tables
    name = "controller"
    cases = [
      { label = "feedback", unset = ["controller.feedforward"] },
      { label = "combined", set = { "controller.feedforward.mode" = "table" } },
    ]

    [[random]]                   # Monte-Carlo draws (``samples`` of them, seeded)
    path = "bench.Fc"
    distribution = "uniform"     # or normal (mean, std), lognormal (median, sigma)
    low = 1.5
    high = 2.5

Grid axes are crossed with each other, with the ``samples`` Monte-Carlo draws (all random
axes are drawn together per sample) and with the ``repeats`` noise seeds. Paths are the
dotted keys of the experiment file (as ``servofunnel run --set`` uses them); every path is
checked against the experiment schema when the study is loaded.

:func:`load_study` reads and validates a study; errors are one-line
:class:`~servofunnel.config.schema.ConfigError` messages naming the offending entry
(``grid[1].values: must not be empty``).
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from servofunnel.config.schema import (
    ConfigError,
    Field,
    ListOf,
    Section,
    Variant,
    apply_overrides,
    load_toml,
    validate,
)
from servofunnel.experiments.build import experiment_path
from servofunnel.experiments.schema import EXPERIMENT

__all__ = [
    "DISTRIBUTIONS",
    "STUDY",
    "Distribution",
    "GridAxis",
    "Study",
    "load_study",
    "shipped_study_path",
]

DISTRIBUTIONS: tuple[str, ...] = ("uniform", "normal", "lognormal")
"""Accepted ``distribution`` names of a ``[[random]]`` axis."""

STUDY = Section(
    {
        "name": Field(str, "", doc="study name (default: file stem)"),
        "description": Field(str, "", doc="one line"),
        "repeats": Field(int, 1, ge=1, le=100000, doc="noise seeds per point"),
        "samples": Field(int, 0, ge=0, le=10_000_000,
                         doc="Monte-Carlo draws (required >= 1 with [[random]] axes)"),
        "seed": Field(int, 0, ge=0, doc="seed of the Monte-Carlo draws"),
        "batch_size": Field(int, 0, ge=0, le=100000, doc="runs per batch (0: automatic)"),
    },
    doc="a study: a base experiment plus axes (base, set, [[grid]], [[random]] are "
        "checked separately)",
)
"""Schema of the scalar keys of a study file."""

_RANDOM = Variant(
    "distribution",
    {
        "uniform": Section({"path": Field(str), "low": Field(float), "high": Field(float)},
                           doc="uniform on [low, high)"),
        "normal": Section({"path": Field(str), "mean": Field(float), "std": Field(float, gt=0)},
                          doc="normal with mean and standard deviation"),
        "lognormal": Section({"path": Field(str), "median": Field(float, gt=0),
                              "sigma": Field(float, gt=0)},
                             doc="median * exp(sigma * N(0, 1))"),
    },
    doc="one random axis",
)

_GRID_PATH = Section({"path": Field(str), "values": Field(ListOf(float, 0)),
                      "name": Field(str, "")})


@dataclass(frozen=True)
class GridAxis:
    """One grid axis: a list of points, each a set of assignments.

    Attributes
    ----------
    name : str
        Axis name (a results column holding the label when ``labels`` exist).
    points : tuple of dict
        One ``{dotted path: value}`` per point (values are TOML values).
    unsets : tuple of tuple of str
        Per point, the dotted paths removed from the base before the assignments.
    labels : tuple of str
        Per point, its label (empty tuple: no labels).
    """

    name: str
    points: tuple[dict[str, Any], ...]
    unsets: tuple[tuple[str, ...], ...]
    labels: tuple[str, ...] = ()


@dataclass(frozen=True)
class Distribution:
    """One random axis.

    Attributes
    ----------
    path : str
        The experiment field drawn.
    kind : str
        One of :data:`DISTRIBUTIONS`.
    params : dict
        ``low, high`` / ``mean, std`` / ``median, sigma``.
    """

    path: str
    kind: str
    params: dict[str, float]

    def draw(self, rng: Any) -> float:
        """One value drawn with the generator ``rng``.

        Parameters
        ----------
        rng : numpy.random.Generator
            The generator (one per sample and axis, see :mod:`servofunnel.studies.plan`).

        Returns
        -------
        float
        """
        p = self.params
        if self.kind == "uniform":
            return float(rng.uniform(p["low"], p["high"]))
        if self.kind == "normal":
            return float(rng.normal(p["mean"], p["std"]))
        return float(p["median"] * math.exp(p["sigma"] * rng.standard_normal()))


@dataclass(frozen=True)
class Study:
    """A validated study.

    Attributes
    ----------
    name, description : str
        From the file.
    base : dict
        The base experiment document (parsed TOML, before overrides).
    base_label : str
        Where the base came from (shipped name, path, or ``<inline>``).
    fixed : dict
        ``{dotted path: value}`` applied to every run (the ``set`` table).
    grid : tuple of GridAxis
        Crossed grid axes.
    random : tuple of Distribution
        Jointly drawn random axes.
    samples, repeats, seed, batch_size : int
        See :data:`STUDY`.
    source : str
        The study file (``""`` for a dict).
    raw : dict
        The study document as parsed (kept for the store's ``study.json``).
    """

    name: str
    description: str
    base: dict[str, Any]
    base_label: str
    fixed: dict[str, Any]
    grid: tuple[GridAxis, ...]
    random: tuple[Distribution, ...]
    samples: int
    repeats: int
    seed: int
    batch_size: int
    source: str = ""
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)


def shipped_study_path(name: str) -> Path:
    """Path of a shipped study file (``name`` with or without ``.toml``).

    Parameters
    ----------
    name : str
        E.g. ``"sampling_rates"``.

    Returns
    -------
    Path

    Raises
    ------
    ConfigError
        If there is no such shipped study.
    """
    from importlib import resources

    stem = name[:-5] if name.endswith(".toml") else name
    f = resources.files("servofunnel.studies") / "data" / f"{stem}.toml"
    if not f.is_file():
        raise ConfigError("", f"study {name!r}: no such file or shipped study")
    return Path(str(f))


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested tables -> ``{dotted path: leaf value}`` (TOML dotted keys and quoted keys)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _literal(value: Any) -> str:
    """A TOML literal for an override value (scalars and lists)."""
    from servofunnel.config.schema import dump_toml

    return dump_toml({"v": value})[4:].strip()


def overrides_for(assign: Mapping[str, Any]) -> list[str]:
    """``{path: value}`` -> ``["path=literal", ...]`` for :func:`apply_overrides`.

    Parameters
    ----------
    assign : mapping
        Dotted paths to scalar or list values.

    Returns
    -------
    list of str
    """
    return [f"{k}={_literal(v)}" for k, v in assign.items()]


def unset_paths(doc: dict[str, Any], paths: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """A copy of ``doc`` with the dotted ``paths`` removed (absent keys are ignored).

    Parameters
    ----------
    doc : dict
        A parsed experiment document.
    paths : sequence of str
        Dotted keys to remove.

    Returns
    -------
    dict
    """
    out = copy.deepcopy(doc)
    for path in paths:
        *head, last = path.split(".")
        t: Any = out
        for seg in head:
            t = t.get(seg) if isinstance(t, dict) else None
            if t is None:
                break
        if isinstance(t, dict):
            t.pop(last, None)
    return out


def _check_unset(path: str, where: str) -> None:
    """An unset path must name a key of the experiment schema (any key may be absent)."""
    node: Any = EXPERIMENT
    for seg in path.split("."):
        if isinstance(node, Section):
            kids = node.fields
        elif isinstance(node, Variant):
            kids = {k: v for sec in node.options.values() for k, v in sec.fields.items()}
        else:
            kids = {}
        if seg not in kids:
            raise ConfigError(where, f"{path!r} is not an experiment field or table")
        node = kids[seg]


def _resolve_base(value: Any, source_dir: Path | None) -> tuple[dict[str, Any], str]:
    if isinstance(value, Mapping):
        return dict(value), "<inline>"
    if not isinstance(value, str) or not value:
        raise ConfigError("base", "expected an experiment name, a path or a table")
    p = Path(value)
    if not p.is_absolute() and source_dir is not None:
        p = source_dir / p
    if p.is_file():
        return load_toml(p), str(p)
    try:
        return load_toml(experiment_path(value)), value
    except ConfigError:
        raise
    except Exception:
        raise ConfigError("base", f"{value!r}: no such file or shipped experiment") from None


def _check_values(values: Any, where: str) -> list[Any]:
    if not isinstance(values, list):
        raise ConfigError(where, "expected a list of values")
    if not values:
        raise ConfigError(where, "must not be empty")
    return values


def _parse_grid(i: int, item: Any) -> GridAxis:
    where = f"grid[{i}]"
    if not isinstance(item, Mapping):
        raise ConfigError(where, "expected a table ([[grid]])")
    forms = [k for k in ("path", "paths", "cases") if k in item]
    if len(forms) != 1:
        raise ConfigError(where, "give exactly one of path (with values), paths (with values) "
                                 "or cases")
    known = {"path": {"path", "values", "name", "labels"},
             "paths": {"paths", "values", "name", "labels"},
             "cases": {"cases", "name"}}[forms[0]]
    for k in item:
        if k not in known:
            raise ConfigError(f"{where}.{k}", f"unknown key (known: {', '.join(sorted(known))})")
    name = item.get("name", "")
    if not isinstance(name, str):
        raise ConfigError(f"{where}.name", "expected a string")
    if forms[0] == "cases":
        cases = _check_values(item["cases"], f"{where}.cases")
        points, unsets, labels = [], [], []
        for j, case in enumerate(cases):
            cw = f"{where}.cases[{j}]"
            if not isinstance(case, Mapping):
                raise ConfigError(cw, "expected a table {label = ..., set = {...}, unset = [...]}")
            for k in case:
                if k not in ("label", "set", "unset"):
                    raise ConfigError(f"{cw}.{k}", "unknown key (known: label, set, unset)")
            label = case.get("label")
            if not isinstance(label, str) or not label:
                raise ConfigError(f"{cw}.label", "required: a non-empty string")
            s = case.get("set", {})
            if not isinstance(s, Mapping):
                raise ConfigError(f"{cw}.set", "expected a table of dotted paths")
            u = case.get("unset", [])
            if not isinstance(u, list) or not all(isinstance(x, str) and x for x in u):
                raise ConfigError(f"{cw}.unset", "expected a list of dotted paths")
            if not s and not u:
                raise ConfigError(cw, "a case must set or unset something")
            for x in u:
                _check_unset(x, f"{cw}.unset")
            points.append(_flatten(s))
            unsets.append(tuple(u))
            labels.append(label)
        if len(set(labels)) != len(labels):
            raise ConfigError(f"{where}.cases", "labels must be unique")
        return GridAxis(name or f"grid{i}", tuple(points), tuple(unsets), tuple(labels))
    values = _check_values(item.get("values"), f"{where}.values")
    if forms[0] == "path":
        path = item["path"]
        if not isinstance(path, str) or not path:
            raise ConfigError(f"{where}.path", "expected a dotted path")
        points = [{path: v} for v in values]
    else:
        paths = item["paths"]
        if (not isinstance(paths, list) or not paths
                or not all(isinstance(x, str) and x for x in paths)):
            raise ConfigError(f"{where}.paths", "expected a non-empty list of dotted paths")
        if len(set(paths)) != len(paths):
            raise ConfigError(f"{where}.paths", "paths must be unique")
        points = []
        for j, v in enumerate(values):
            if not isinstance(v, list) or len(v) != len(paths):
                raise ConfigError(f"{where}.values[{j}]",
                                  f"expected a list of {len(paths)} values (one per path)")
            points.append(dict(zip(paths, v, strict=True)))
    labels = item.get("labels", [])
    if labels:
        if (not isinstance(labels, list) or len(labels) != len(values)
                or not all(isinstance(x, str) and x for x in labels)):
            raise ConfigError(f"{where}.labels", f"expected {len(values)} non-empty strings")
        if len(set(labels)) != len(labels):
            raise ConfigError(f"{where}.labels", "labels must be unique")
    default_name = item["path"] if forms[0] == "path" else f"grid{i}"
    return GridAxis(name or default_name, tuple(points), tuple(() for _ in points), tuple(labels))


def _parse_random(i: int, item: Any) -> Distribution:
    where = f"random[{i}]"
    if not isinstance(item, Mapping):
        raise ConfigError(where, "expected a table ([[random]])")
    cfg = validate(_RANDOM, item, where)
    kind = cfg.pop("distribution")
    path = cfg.pop("path")
    if kind == "uniform" and not cfg["high"] > cfg["low"]:
        raise ConfigError(f"{where}.high", f"must be > low = {cfg['low']}, got {cfg['high']}")
    return Distribution(path, kind, {k: float(v) for k, v in cfg.items()})


def _check_paths(base: dict, fixed: dict, grid: tuple[GridAxis, ...],
                 random: tuple[Distribution, ...]) -> None:
    """Every assigned path must exist in the experiment schema (for its variant)."""
    doc = apply_overrides(base, overrides_for(fixed), EXPERIMENT) if fixed else base
    for gi, ax in enumerate(grid):
        for j, (pt, un) in enumerate(zip(ax.points, ax.unsets, strict=True)):
            try:
                apply_overrides(unset_paths(doc, un), overrides_for(pt), EXPERIMENT)
            except ConfigError as exc:
                raise ConfigError(f"grid[{gi}] point {j}", str(exc)) from None
    for ri, dist in enumerate(random):
        try:
            apply_overrides(doc, [f"{dist.path}=1.0"], EXPERIMENT)
        except ConfigError as exc:
            raise ConfigError(f"random[{ri}].path", str(exc)) from None


def load_study(source: str | os.PathLike[str] | Mapping[str, Any]) -> Study:
    """Read and validate a study file (a path, a shipped study name, or a dict).

    Parameters
    ----------
    source : str, os.PathLike or mapping
        The study TOML file, the name of a shipped study (``"sampling_rates"``), or the
        parsed document. A relative ``base`` path is relative to the study file.

    Returns
    -------
    Study

    Raises
    ------
    ConfigError
        One line naming the offending entry: unknown key or path, empty axis, bad
        distribution parameters, a grid value out of its field's range, ...
    """
    if isinstance(source, Mapping):
        data, label, stem, sdir = dict(source), "", "study", None
    else:
        p = Path(source)
        if not p.exists() and not p.suffix:
            p = shipped_study_path(p.name)
        data, label, stem, sdir = load_toml(p), str(p), p.stem, p.parent
    try:
        return _parse(data, label, stem, sdir)
    except ConfigError as exc:
        raise (exc.with_file(label) if label else exc) from None


def _parse(data: dict, label: str, stem: str, sdir: Path | None) -> Study:
    special = {"base", "set", "grid", "random"}
    scalars = {k: v for k, v in data.items() if k not in special}
    cfg = validate(STUDY, scalars)
    if "base" not in data:
        raise ConfigError("base", "required: an experiment name, a path, or a table")
    base, base_label = _resolve_base(data["base"], sdir)
    fixed_raw = data.get("set", {})
    if not isinstance(fixed_raw, Mapping):
        raise ConfigError("set", "expected a table of dotted paths")
    fixed = _flatten(fixed_raw)
    grid_raw = data.get("grid", [])
    random_raw = data.get("random", [])
    if not isinstance(grid_raw, list):
        raise ConfigError("grid", "expected an array of tables ([[grid]])")
    if not isinstance(random_raw, list):
        raise ConfigError("random", "expected an array of tables ([[random]])")
    for key, items in (("grid", grid_raw), ("random", random_raw)):
        if key in data and not items:
            raise ConfigError(key, f"must not be empty: give at least one [[{key}]] table, or "
                                   f"leave {key} out")
    grid = tuple(_parse_grid(i, g) for i, g in enumerate(grid_raw))
    random = tuple(_parse_random(i, r) for i, r in enumerate(random_raw))
    if random and cfg["samples"] < 1:
        raise ConfigError("samples", f"must be >= 1 with {len(random)} [[random]] axes, got "
                                     f"{cfg['samples']}")
    if not random and cfg["samples"] > 0:
        raise ConfigError("samples", "needs at least one [[random]] axis")
    names = [ax.name for ax in grid]
    if len(set(names)) != len(names):
        raise ConfigError("grid", f"axis names must be unique, got {names}")
    seen: dict[str, str] = {}
    for gi, ax in enumerate(grid):
        for path in {k for pt in ax.points for k in pt}:
            if path in seen:
                raise ConfigError(f"grid[{gi}]", f"{path!r} is already varied by {seen[path]}")
            seen[path] = f"grid[{gi}]"
    for ri, dist in enumerate(random):
        if dist.path in seen:
            raise ConfigError(f"random[{ri}].path", f"{dist.path!r} is already varied by "
                                                    f"{seen[dist.path]}")
        seen[dist.path] = f"random[{ri}]"
    if cfg["repeats"] > 1 and "seed" in seen:
        raise ConfigError("repeats", f"'seed' is already varied by {seen['seed']}")
    try:
        apply_overrides(base, [], EXPERIMENT)
        _check_paths(base, fixed, grid, random)
    except ConfigError as exc:
        raise exc if exc.path else ConfigError("base", str(exc)) from None
    return Study(
        name=cfg["name"] or stem,
        description=cfg["description"],
        base=base,
        base_label=base_label,
        fixed=fixed,
        grid=grid,
        random=random,
        samples=cfg["samples"],
        repeats=cfg["repeats"],
        seed=cfg["seed"],
        batch_size=cfg["batch_size"],
        source=label,
        raw=copy.deepcopy(data),
    )
