"""The one-at-a-time sensitivity study over the bench values the paper does not give."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from servofunnel.errors import UserError

__all__ = [
    "SENSITIVITY_GRID",
    "SENSITIVITY_RATIONALE",
    "bench_table",
    "override_literal",
    "sensitivity_settings",
]

SENSITIVITY_GRID: dict[str, tuple[float, ...]] = {
    "counts_per_rev": (2500.0, 5000.0, 10000.0, 20000.0, 40000.0),
    "cutoff_hz": (25.0, 50.0, 100.0, 200.0, 400.0),
    "delay": (0, 1, 3),
    "Fc": (0.0, 1.0, 2.0, 3.0, 4.0),
    "noise_std": (0.0, 0.01, 0.03, 0.1),
}
"""Bench values varied one at a time (each range contains the documented default)."""

SENSITIVITY_RATIONALE: dict[str, str] = {
    "counts_per_rev": "encoder resolution, factor 2 steps from a 625-line to a 10000-line "
    "encoder (4x quadrature); sets the velocity quantisation 2 pi / (counts dt)",
    "cutoff_hz": "velocity low-pass cutoff from 7x above the 3.6 Hz torsional mode to just "
    "below the 1 kHz loop's Nyquist frequency",
    "delay": "transport delay in whole samples: none (ideal), the default computation delay, and "
    "a slow I/O path of three samples",
    "Fc": "Coulomb friction level on the driven flywheel, 0 to twice the value inferred from "
    "P_ffw5",
    "noise_std": "white noise on the velocity estimate, from none to 10x the sampling-jitter "
    "estimate",
}
"""Why each range of :data:`SENSITIVITY_GRID` was chosen."""


def sensitivity_settings(grid: Mapping[str, Sequence[Any]]) -> list[tuple[str, Any, bool]]:
    """The bench settings of a sensitivity study: each grid value, plus the default.

    Parameters
    ----------
    grid : mapping of str to sequence
        Bench value name (a key of
        :data:`~servofunnel.sim.bench.presets.TORSIONAL_DEFAULTS`) -> values to try.

    Returns
    -------
    list of (str, object, bool)
        ``(name, value, is_default)`` per setting, sorted by value within each name; the
        default is added when the grid lacks it.

    Raises
    ------
    UserError
        If a name is not a bench value.
    """
    from servofunnel.sim.bench.presets import TORSIONAL_DEFAULTS

    rows = []
    for p, values in grid.items():
        if p not in TORSIONAL_DEFAULTS:
            raise UserError(
                f"sensitivity grid: unknown bench value {p!r} "
                f"(known: {', '.join(TORSIONAL_DEFAULTS)})"
            )
        default = TORSIONAL_DEFAULTS[p][0]
        vals = list(values)
        if not any(v == default for v in vals):
            vals.append(default)
        for v in sorted(vals):
            rows.append((p, v, v == default))
    return rows


def bench_table(used: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Value, unit and source of each bench value a run used.

    The run's own description marks every value passed by the experiment builder as an
    override; the unit and the documented source come from
    :data:`~servofunnel.sim.bench.presets.TORSIONAL_DEFAULTS` wherever the value is the default.

    Parameters
    ----------
    used : mapping of str to mapping
        The run's bench description: value name -> ``{"value", "unit", "source"}``
        (unit and source optional).

    Returns
    -------
    dict of str to dict
        Value name -> ``{"value", "unit", "source"}``.
    """
    from servofunnel.sim.bench.presets import TORSIONAL_DEFAULTS

    table = {}
    for k, d in used.items():
        value = d.get("value")
        default = TORSIONAL_DEFAULTS.get(k)
        if default is not None and value == default[0]:
            source = default[2]
        elif default is not None and k == "Fs" and value == used.get("Fc", {}).get("value"):
            source = f"follows Fc ({default[2]})"
        else:
            source = (
                f"set by the experiment file (default {default[0]!r})"
                if default
                else d.get("source", "")
            )
        table[k] = {
            "value": value,
            "unit": d.get("unit", default[1] if default else ""),
            "source": source,
        }
    return table


def override_literal(v: Any) -> str:
    """The ``key=value`` override text of a bench value.

    Parameters
    ----------
    v : int or float
        The value; an ``int`` (not a ``bool``) is written as an integer, anything else as
        ``repr(float(v))``.

    Returns
    -------
    str
        A literal that the override parser reads back as ``v``.
    """
    return str(int(v)) if isinstance(v, int) and not isinstance(v, bool) else repr(float(v))
