"""The calibration study file: the space of bench hypotheses and the study's budget.

A calibration study (TOML, shipped in ``servofunnel/paper/data/``) lists the bench values
it varies and how the search spends its budget:

.. code-block:: toml

    name = "calibration"
    seed = 1                 # Sobol scrambling and CMA-ES seed
    screen = 2048            # Sobol candidates (stage 1)
    screen_seeds = 5         # noise seeds of each screened bench (0 .. screen_seeds-1)
    confirm = 48             # best candidates completed to all seeds (stage 2)
    seeds = 5                # noise seeds of a confirmed bench (0 .. seeds-1)
    cma_generations = 12     # CMA-ES refinement around the best confirmed bench (stage 3)
    cma_popsize = 8
    cma_sigma = 0.12         # initial step in the unit cube

    [[axis]]                 # a continuous value: linear or log scale
    key = "Fc"               # a torsional_bench key (or I1_rel, ... see REL_KEYS)
    low = 1.0
    high = 3.0
    scale = "linear"         # or "log"
    reason = "Coulomb friction of the drive's bearing, 0.5x .. 1.5x the P_ffw5 inference"

    [[axis]]                 # a discrete choice (changes the compiled structure)
    key = "delay"
    choices = [0, 1, 2]
    reason = "..."

Every axis maps one coordinate of the unit cube ``[0, 1)^d`` (Sobol points, CMA-ES
steps) to a bench value; :meth:`Space.bench_values` turns a point into
``torsional_bench`` keyword arguments. Keys ending in ``_rel`` scale the paper's nominal
``I1, I2, k, d`` (deviations of the identified values); ``Fs_ratio`` sets
``Fs = Fs_ratio * Fc`` (the Stribeck breakaway peak). With a motor rotor on a hub the
bench's plant substeps are raised to :data:`ROTOR_SUBSTEPS` (the hub mode must be resolved).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.errors import UserError
from servofunnel.paper.findings import FINDINGS
from servofunnel.sim.bench.presets import DRIVE_TRAIN_DEFAULTS, MAX_OMEGA_H, TORSIONAL_DEFAULTS

__all__ = [
    "FINDING_IDS",
    "REL_KEYS",
    "ROTOR_SUBSTEPS",
    "TIMING_TARGETS",
    "Axis",
    "CalibrationError",
    "CalibrationStudy",
    "Space",
    "bench_id",
    "load_calibration",
    "shipped_calibration_path",
    "unit_points",
]

FINDING_IDS: tuple[str, ...] = tuple(f"F{i + 1}" for i in range(len(FINDINGS)))
"""The findings every bench is evaluated on."""
TIMING_TARGETS: tuple[float, float] = (5.0, 10.0)
"""The paper's exit times of P_fb6 feedback only at 1 kHz and 2 kHz, s."""

REL_KEYS: dict[str, str] = {"I1_rel": "I1", "I2_rel": "I2", "k_rel": "k", "d_rel": "d"}
"""Axis keys that multiply the paper's nominal value of a plant parameter."""

ROTOR_SUBSTEPS = 4
"""Least plant substeps per sample of a bench with a motor rotor on a hub; raised so that
``2 pi (1.05 hub_hz) (1 ms / substeps)`` stays below
:data:`servofunnel.sim.bench.presets.MAX_OMEGA_H` (4 resolve hub modes up to about 360 Hz
at 1 kHz; the shaft raises the upper mode above ``hub_hz`` by well under 5 %)."""

_BENCH_KEYS = set(TORSIONAL_DEFAULTS) | set(DRIVE_TRAIN_DEFAULTS)
_EXTRA_KEYS = set(REL_KEYS) | {"Fs_ratio", "drive"}
DRIVES: dict[str, dict[str, Any]] = {
    "two_mass": {},
    "rotor_flywheel_encoder": {"encoder": "flywheel"},
    "rotor_rotor_encoder": {"encoder": "rotor"},
}
"""The ``drive`` axis: the paper's two masses, or a rotor on a hub with the encoder on
flywheel 1 or on the rotor (``rotor_fraction`` then comes from its own axis)."""


class CalibrationError(UserError):
    """A calibration study file or its output directory is invalid."""


@dataclass(frozen=True)
class Axis:
    """One varied bench value.

    Attributes
    ----------
    key : str
        ``torsional_bench`` key, a ``*_rel`` key, ``Fs_ratio`` or ``drive``.
    low, high : float
        Range of a continuous axis (``low < high``; ``low > 0`` for ``scale = "log"``).
    scale : str
        ``"linear"`` or ``"log"``.
    choices : tuple
        The values of a discrete axis (then ``low``/``high`` are unused).
    reason : str
        Why the range (the hypothesis' source).
    """

    key: str
    low: float = math.nan
    high: float = math.nan
    scale: str = "linear"
    choices: tuple[Any, ...] = ()
    reason: str = ""

    @property
    def discrete(self) -> bool:
        """Whether the axis is a choice (a structural switch)."""
        return bool(self.choices)

    def value(self, x: float) -> Any:
        """The value at unit-cube coordinate ``x`` in ``[0, 1]`` (clipped).

        Parameters
        ----------
        x : float
            Coordinate; values outside ``[0, 1]`` are clipped to it.

        Returns
        -------
        object
            A choice of a discrete axis (``[0, 1]`` split into equal intervals), else a
            float in ``[low, high]``, linear or logarithmic in ``x``.
        """
        x = min(max(float(x), 0.0), 1.0)
        if self.discrete:
            return self.choices[min(int(x * len(self.choices)), len(self.choices) - 1)]
        if self.scale == "log":
            return float(math.exp(math.log(self.low) + x * math.log(self.high / self.low)))
        return float(self.low + x * (self.high - self.low))

    def coordinate(self, value: Any) -> float:
        """The unit-cube coordinate of ``value`` (the middle of a choice's interval).

        Parameters
        ----------
        value : object
            One of :attr:`choices` for a discrete axis, else a number (``> 0`` on a log
            axis); values outside ``[low, high]`` give coordinates outside ``[0, 1]``.

        Returns
        -------
        float
            The inverse of :meth:`value`.

        Raises
        ------
        ValueError
            If ``value`` is not one of the choices of a discrete axis.
        """
        if self.discrete:
            return (self.choices.index(value) + 0.5) / len(self.choices)
        if self.scale == "log":
            return math.log(value / self.low) / math.log(self.high / self.low)
        return (value - self.low) / (self.high - self.low)


@dataclass(frozen=True)
class Space:
    """The hypothesis space: the axes and the bench values every candidate shares.

    Attributes
    ----------
    axes : tuple of Axis
    fixed : dict
        ``torsional_bench`` keys set for every candidate.
    """

    axes: tuple[Axis, ...]
    fixed: dict[str, Any] = field(default_factory=dict)

    @property
    def names(self) -> tuple[str, ...]:
        """The axis keys, in order."""
        return tuple(a.key for a in self.axes)

    def point(self, x: Sequence[float]) -> dict[str, Any]:
        """Axis values at unit-cube point ``x`` (one coordinate per axis).

        Parameters
        ----------
        x : sequence of float
            One coordinate in ``[0, 1]`` per axis (clipped), in :attr:`axes` order.

        Returns
        -------
        dict
            Axis key -> value.

        Raises
        ------
        CalibrationError
            If ``x`` does not have one coordinate per axis.
        """
        if len(x) != len(self.axes):
            raise CalibrationError(f"point: need {len(self.axes)} coordinates, got {len(x)}")
        return {a.key: a.value(xi) for a, xi in zip(self.axes, x, strict=True)}

    def bench_values(self, point: Mapping[str, Any]) -> dict[str, Any]:
        """``torsional_bench`` keyword arguments for a point's axis values.

        Parameters
        ----------
        point : mapping
            Axis key -> value (from :meth:`point`).

        Returns
        -------
        dict
            Only keys that differ from the documented twin or are needed by the drive.
        """
        out: dict[str, Any] = dict(self.fixed)
        vals = dict(point)
        drive = vals.pop("drive", "two_mass")
        ratio = vals.pop("Fs_ratio", None)
        for rel, key in REL_KEYS.items():
            if rel in vals:
                out[key] = float(vals.pop(rel)) * float(TORSIONAL_DEFAULTS[key][0])
        out.update(vals)
        if ratio is not None:
            out["Fs"] = float(ratio) * float(out.get("Fc", TORSIONAL_DEFAULTS["Fc"][0]))
        if drive == "two_mass":
            for k in ("rotor_fraction", "hub_hz", "hub_zeta", "encoder"):
                out.pop(k, None)
        else:
            out.update(DRIVES[drive])
            out.setdefault("rotor_fraction", 0.25)
            hub = float(out.get("hub_hz", DRIVE_TRAIN_DEFAULTS["hub_hz"][0]))
            need = math.ceil(2.0 * math.pi * 1.05 * hub * 1e-3 / MAX_OMEGA_H)
            out["substeps"] = max(int(out.get("substeps", 4)), ROTOR_SUBSTEPS, need)
        if out.get("current_loop_hz") is not None:
            out.pop("lag", None)
        return out

    def structure(self, point: Mapping[str, Any]) -> str:
        """A label of the point's discrete choices (what changes the compiled code).

        Parameters
        ----------
        point : mapping
            Axis key -> value (from :meth:`point`), with every discrete axis.

        Returns
        -------
        str
            ``"key=value,..."`` over the discrete axes, ``"-"`` if there are none.
        """
        return ",".join(f"{a.key}={point[a.key]}" for a in self.axes if a.discrete) or "-"


def bench_id(values: Mapping[str, Any]) -> str:
    """A stable 16-hex-digit id of a set of bench values (key order does not matter).

    Parameters
    ----------
    values : mapping
        ``torsional_bench`` keyword arguments (values JSON-serialisable, else by ``str``).

    Returns
    -------
    str
        The first 16 hex digits of the SHA-256 of the sorted JSON.
    """
    text = json.dumps({k: values[k] for k in sorted(values)}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class CalibrationStudy:
    """A calibration study: the space and the budget of its three stages.

    Attributes
    ----------
    name : str
    path : str
        The file it was read from (cited by the calibrated preset's sources).
    seed : int
        Seed of the Sobol scrambling and of CMA-ES.
    screen : int
        Sobol candidates of stage 1.
    screen_seeds : int
        Noise seeds of each screened bench (``1 <= screen_seeds <= seeds``).
    confirm : int
        Best stage-1 candidates completed to all :attr:`seeds` (stage 2).
    seeds : int
        Noise seeds per confirmed bench.
    cma_generations, cma_popsize : int
        Stage 3: CMA-ES generations and population around the best confirmed bench.
    cma_sigma : float
        Initial CMA-ES step in the unit cube.
    space : Space
    """

    name: str
    path: str
    seed: int
    screen: int
    screen_seeds: int
    confirm: int
    seeds: int
    cma_generations: int
    cma_popsize: int
    cma_sigma: float
    space: Space


def _int(data: Mapping[str, Any], key: str, default: int, low: int) -> int:
    v = data.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise CalibrationError(f"{key}: must be an integer >= {low}, got {v!r}")
    return v


def _axis(i: int, item: Any) -> Axis:
    where = f"axis[{i}]"
    if not isinstance(item, dict):
        raise CalibrationError(f"{where}: must be a table, got {item!r}")
    unknown = sorted(set(item) - {"key", "low", "high", "scale", "choices", "reason"})
    if unknown:
        raise CalibrationError(f"{where}: unknown field(s) {unknown}")
    key = item.get("key")
    if key not in _BENCH_KEYS | _EXTRA_KEYS:
        raise CalibrationError(
            f"{where}.key: must be a torsional_bench key, *_rel, Fs_ratio or drive, got {key!r}"
        )
    reason = str(item.get("reason", ""))
    if not reason:
        raise CalibrationError(f"{where}.reason: every axis needs its reason (source)")
    if "choices" in item:
        ch = item["choices"]
        if not isinstance(ch, list) or not ch:
            raise CalibrationError(f"{where}.choices: must be a non-empty list")
        if key == "drive" and not set(ch) <= set(DRIVES):
            raise CalibrationError(f"{where}.choices: drive must be among {sorted(DRIVES)}")
        return Axis(key, choices=tuple(ch), reason=reason)
    try:
        low, high = float(item["low"]), float(item["high"])
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{where}: needs numbers low and high, or choices") from None
    scale = item.get("scale", "linear")
    if scale not in ("linear", "log"):
        raise CalibrationError(f"{where}.scale: must be 'linear' or 'log', got {scale!r}")
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        raise CalibrationError(f"{where}: need finite low < high, got {low} .. {high}")
    if scale == "log" and low <= 0:
        raise CalibrationError(f"{where}.low: must be > 0 on a log scale, got {low}")
    return Axis(key, low, high, scale, reason=reason)


def load_calibration(source: str | os.PathLike[str]) -> CalibrationStudy:
    """Read and validate a calibration study file (a path, or a shipped study's name).

    Parameters
    ----------
    source : str or path
        A TOML file, or the name of a shipped study (``"calibration"``,
        ``"calibration_tiny"``).

    Returns
    -------
    CalibrationStudy

    Raises
    ------
    CalibrationError
        One line naming the offending entry.
    """
    path = Path(source)
    if not path.suffix:
        path = shipped_calibration_path(str(source))
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"calibration study: no file {str(path)!r}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"calibration study {path.name}: invalid TOML ({exc})") from None
    known = {"name", "description", "seed", "screen", "screen_seeds", "confirm", "seeds"}
    known |= {"cma_generations"}
    known |= {"cma_popsize", "cma_sigma", "axis", "fixed"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise CalibrationError(f"calibration study {path.name}: unknown key(s) {unknown}")
    axes = tuple(_axis(i, a) for i, a in enumerate(data.get("axis", [])))
    if not axes:
        raise CalibrationError("axis: a calibration study needs at least one [[axis]]")
    keys = [a.key for a in axes]
    if len(set(keys)) != len(keys):
        raise CalibrationError(f"axis: every key at most once, got {keys}")
    fixed = data.get("fixed", {})
    if not isinstance(fixed, dict) or not set(fixed) <= _BENCH_KEYS:
        raise CalibrationError(f"fixed: must be a table of torsional_bench keys, got {fixed!r}")
    sigma = data.get("cma_sigma", 0.12)
    if isinstance(sigma, bool) or not isinstance(sigma, int | float) or not 0 < sigma <= 0.5:
        raise CalibrationError(f"cma_sigma: must be in (0, 0.5], got {sigma!r}")
    screen = _int(data, "screen", 2048, 1)
    confirm = _int(data, "confirm", 48, 0)
    if confirm > screen:
        raise CalibrationError(f"confirm: must be <= screen = {screen}, got {confirm}")
    seeds = _int(data, "seeds", 5, 1)
    screen_seeds = _int(data, "screen_seeds", seeds, 1)
    if screen_seeds > seeds:
        raise CalibrationError(f"screen_seeds: must be <= seeds = {seeds}, got {screen_seeds}")
    return CalibrationStudy(
        name=str(data.get("name", path.stem)),
        path=path.name
        if path.parent == shipped_calibration_path("calibration").parent
        else str(path),
        seed=_int(data, "seed", 1, 0),
        screen=screen,
        screen_seeds=screen_seeds,
        confirm=confirm,
        seeds=seeds,
        cma_generations=_int(data, "cma_generations", 12, 0),
        cma_popsize=_int(data, "cma_popsize", 8, 2),
        cma_sigma=float(sigma),
        space=Space(axes, dict(fixed)),
    )


def shipped_calibration_path(name: str) -> Path:
    """The path of a shipped calibration study (``servofunnel/paper/data/<name>.toml``).

    Parameters
    ----------
    name : str
        The study's file stem, e.g. ``"calibration"``.

    Returns
    -------
    pathlib.Path
        The TOML file.

    Raises
    ------
    CalibrationError
        If there is no such study.
    """
    base = Path(str(resources.files("servofunnel.paper") / "data"))
    path = base / f"{name}.toml"
    if not path.is_file():
        have = sorted(p.stem for p in base.glob("*.toml"))
        raise CalibrationError(f"calibration study: no shipped study {name!r} (have: {have})")
    return path


def unit_points(n: int, d: int, seed: int) -> np.ndarray:
    """``n`` scrambled Sobol points in ``[0, 1)^d`` (the first ``n`` of a base-2 sequence).

    Parameters
    ----------
    n, d : int
        Number of points (>= 1) and dimensions (>= 1).
    seed : int
        Scrambling seed.
    """
    from scipy.stats import qmc

    m = max(0, math.ceil(math.log2(n)))
    pts = qmc.Sobol(d, scramble=True, seed=seed).random_base2(m)
    return pts[:n]
