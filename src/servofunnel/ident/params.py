"""Which bench values a fit may estimate: names, defaults, bounds, initial values.

The names are those of the bench preset (:data:`~servofunnel.sim.bench.TORSIONAL_DEFAULTS`),
with the component as a prefix where the preset's flat key is ambiguous:

=====================  ==================  =======================================
name                   ``[bench]`` key     meaning
=====================  ==================  =======================================
``I1``, ``I2``         ``I1``, ``I2``      inertias, kg m^2
``k``, ``d``           ``k``, ``d``        shaft stiffness N m/rad, damping N m s/rad
``actuator.gain``      ``gain``            N m per input unit
``actuator.lag``       ``lag``             s, first-order torque lag (> 0 when fitted)
``friction.Fc``        ``Fc``              N m, Coulomb level on phi1
``friction.Fs``        ``Fs``              N m, breakaway level (default: follows Fc)
``friction.vs``        ``vs``              rad/s, Stribeck velocity
``friction.viscous``   ``viscous``         N m s/rad, viscous friction on phi1
``delay``              ``delay``           whole samples (integer: enumerated)
=====================  ==================  =======================================

The flat ``[bench]`` key is accepted as an alias (``gain`` for ``actuator.gain``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from servofunnel.errors import UserError
from servofunnel.sim.bench.presets import TORSIONAL_DEFAULTS

__all__ = [
    "CONTINUOUS",
    "PARAMETERS",
    "IdentError",
    "ParamSpec",
    "bench_key",
    "canonical_name",
    "parse_params",
]


class IdentError(UserError):
    """Bad identification input: one line naming the field and the accepted values."""


#: canonical name -> [bench] key of every continuous parameter the twin can fit
CONTINUOUS: dict[str, str] = {
    "I1": "I1",
    "I2": "I2",
    "k": "k",
    "d": "d",
    "actuator.gain": "gain",
    "actuator.lag": "lag",
    "friction.Fc": "Fc",
    "friction.Fs": "Fs",
    "friction.vs": "vs",
    "friction.viscous": "viscous",
}
#: every fittable name, in report order (``delay`` is the integer one)
PARAMETERS: tuple[str, ...] = (*CONTINUOUS, "delay")
_ALIASES = {v: k for k, v in CONTINUOUS.items()}


def canonical_name(name: str) -> str:
    """The canonical parameter name of ``name`` (a canonical name or its ``[bench]`` key).

    Parameters
    ----------
    name : str
        One of :data:`PARAMETERS` or its ``[bench]`` key; surrounding blanks are ignored.

    Returns
    -------
    str
        The canonical name.

    Raises
    ------
    IdentError
        For an unknown name, listing the known ones.
    """
    n = name.strip()
    if n in PARAMETERS:
        return n
    if n in _ALIASES:
        return _ALIASES[n]
    raise IdentError(f"--params: unknown parameter {name!r}; known: {', '.join(PARAMETERS)}")


def bench_key(name: str) -> str:
    """The ``[bench]`` key (``torsional_bench`` keyword) of a canonical name.

    Parameters
    ----------
    name : str
        A canonical name, one of :data:`PARAMETERS`.

    Returns
    -------
    str
        The ``[bench]`` key (``"delay"`` for the delay).

    Raises
    ------
    KeyError
        If ``name`` is not canonical.
    """
    return "delay" if name == "delay" else CONTINUOUS[name]


def _default_bounds(name: str, value: float) -> tuple[float, float]:
    if name == "delay":
        lo = max(0, int(value) - 2)
        return float(lo), float(int(value) + 2)
    if name == "actuator.lag":
        return 1e-6, 0.05
    if name == "friction.viscous" or value == 0:
        return 0.0, 1.0 if value == 0 else 10.0 * abs(value)
    if name == "d":
        return 0.0, 20.0 * value
    return value / 10.0, value * 10.0


@dataclass(frozen=True)
class ParamSpec:
    """One fitted parameter: canonical name, initial value and bounds.

    Attributes
    ----------
    name : str
        Canonical name (:data:`PARAMETERS`).
    init : float
        Initial value (the preset's unless given).
    lower, upper : float
        Bounds, ``lower <= init <= upper``; for ``delay`` the enumerated range.
    """

    name: str
    init: float
    lower: float
    upper: float

    @property
    def integer(self) -> bool:
        """Whether the parameter is integer-valued (enumerated, not a gradient variable)."""
        return self.name == "delay"

    @property
    def scale(self) -> float:
        """Scale of the optimisation variable (the initial value, or the upper bound)."""
        return abs(self.init) if self.init != 0 else max(abs(self.upper), 1e-12)


def _number(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise IdentError(f"{what}: expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise IdentError(f"{what}: must be finite, got {text!r}")
    return v


def parse_params(
    names: str | list[str],
    bench_values: dict[str, Any],
    init: dict[str, float] | None = None,
    bounds: dict[str, tuple[float, float]] | None = None,
) -> list[ParamSpec]:
    """Resolve the fitted parameters: names, initial values and bounds.

    Parameters
    ----------
    names : str or list of str
        Comma-separated or listed names (canonical or ``[bench]`` keys), at least one.
    bench_values : dict
        The bench's ``[bench]`` values (``torsional_bench`` keywords): the default initial
        values (``Fs = None`` means it follows ``Fc``; ``lag = 0`` or ``None``: no lag).
    init : dict, optional
        Initial values by name (overrides the bench's).
    bounds : dict, optional
        ``(lower, upper)`` by name (default: a decade around the initial value; ``d`` and
        ``friction.viscous`` from 0; ``actuator.lag`` in ``[1e-6, 0.05]`` s; ``delay``
        the initial value +- 2 samples, not below 0).

    Returns
    -------
    list of ParamSpec
        In the order given.

    Raises
    ------
    IdentError
        On an unknown or repeated name, a name in ``init`` or ``bounds`` that is not
        fitted, bounds with ``lower > upper``, or an initial value outside its bounds.
    """
    items = names.split(",") if isinstance(names, str) else list(names)
    items = [s for s in (x.strip() for x in items) if s]
    if not items:
        raise IdentError("--params: name at least one parameter; known: " + ", ".join(PARAMETERS))
    canon = [canonical_name(n) for n in items]
    dup = sorted({n for n in canon if canon.count(n) > 1})
    if dup:
        raise IdentError(f"--params: parameter(s) named twice: {', '.join(dup)}")
    init = {canonical_name(k): v for k, v in (init or {}).items()}
    bounds = {canonical_name(k): v for k, v in (bounds or {}).items()}
    for label, given in (("--init", init), ("--bounds", bounds)):
        extra = sorted(set(given) - set(canon))
        if extra:
            raise IdentError(f"{label}: {', '.join(extra)} not among the fitted --params")
    specs = []
    for n in canon:
        key = bench_key(n)
        default = bench_values.get(key, TORSIONAL_DEFAULTS[key][0])
        if key == "Fs" and default is None:
            default = bench_values.get("Fc", TORSIONAL_DEFAULTS["Fc"][0])
        if key == "lag" and not default:
            default = TORSIONAL_DEFAULTS["lag"][0]
        v0 = float(init.get(n, default))
        if n == "delay" and (v0 != int(v0) or v0 < 0):
            raise IdentError(f"--init delay: must be an integer >= 0 samples, got {v0:g}")
        lo, hi = bounds.get(n, _default_bounds(n, v0))
        if n == "delay":
            if lo != int(lo) or hi != int(hi) or lo < 0:
                raise IdentError(f"--bounds delay: must be integers >= 0, got {lo:g}:{hi:g}")
        elif n in ("I1", "I2", "k", "actuator.gain", "actuator.lag", "friction.vs") and lo <= 0:
            raise IdentError(f"--bounds {n}: lower bound must be > 0, got {lo:g}")
        elif lo < 0:
            raise IdentError(f"--bounds {n}: lower bound must be >= 0, got {lo:g}")
        if lo > hi:
            raise IdentError(f"--bounds {n}: lower {lo:g} > upper {hi:g}")
        if not lo <= v0 <= hi:
            raise IdentError(
                f"--init {n}: initial value {v0:g} outside its bounds [{lo:g}, {hi:g}]"
            )
        specs.append(ParamSpec(n, v0, float(lo), float(hi)))
    return specs


def parse_assignments(items: list[str], what: str) -> dict[str, float]:
    """``NAME=VALUE`` items as a dict (for ``--init``).

    Raises
    ------
    IdentError
        On an item without ``=`` or a value that is not a finite number.
    """
    out = {}
    for it in items:
        if "=" not in it:
            raise IdentError(f"{what}: expected NAME=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = _number(v.strip(), f"{what} {k.strip()}")
    return out


def parse_bounds(items: list[str]) -> dict[str, tuple[float, float]]:
    """``NAME=LO:HI`` items as a dict (for ``--bounds``).

    Raises
    ------
    IdentError
        On a malformed item.
    """
    out = {}
    for it in items:
        if "=" not in it or ":" not in it.split("=", 1)[1]:
            raise IdentError(f"--bounds: expected NAME=LO:HI, got {it!r}")
        k, v = it.split("=", 1)
        lo, hi = v.split(":", 1)
        k = k.strip()
        out[k] = (_number(lo, f"--bounds {k}"), _number(hi, f"--bounds {k}"))
    return out
