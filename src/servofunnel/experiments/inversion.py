"""Experiment files: feedforward mode ``stable_inversion`` (non-minimum-phase outputs).

``mode = "stable_inversion"`` solves the servo-constraints of the nominal output as a
boundary value problem with pre- and post-actuation
(:class:`~servofunnel.core.feedforward.stable_inversion.StableInversionFeedforward`,
``T_pre``, ``T_post``), reads the input as a table that starts before ``t0`` (the run
starts at ``-T_pre``, :meth:`servofunnel.sim.simulator.Simulator.run`), and gives the
feedback the inverse model's ``phi1'`` as its reference
(:func:`~servofunnel.core.feedforward.collocated.collocated_plan`).
``output_lambda`` makes the torsional nominal output ``phi1' + lambda (phi2' - phi1')``
(:func:`~servofunnel.core.systems.nonminimum.torsional_relocated`).
"""

from __future__ import annotations

from typing import Any

from servofunnel.config.schema import ConfigError
from servofunnel.core.feedforward import (
    FeedforwardTable,
    InconsistentInitialValues,
    NewtonFailure,
    StableInversionFeedforward,
)
from servofunnel.core.feedforward.collocated import collocated_plan

__all__ = ["check_stable_inversion", "stable_inversion_ffw"]


def check_stable_inversion(cfg: dict, ffw: dict, kind: str) -> None:
    """Check the fields of mode ``stable_inversion`` and ``output_lambda``.

    Parameters
    ----------
    cfg : dict
        The resolved experiment config.
    ffw : dict
        Its ``controller.feedforward`` section.
    kind : str
        The output kind of the torsional preset (``"velocity"`` or ``"angle"``).

    Raises
    ------
    ConfigError
        Naming the field and what it accepts (one line).
    """
    key = "controller.feedforward"
    inversion = ffw["mode"] == "stable_inversion"
    for name in ("T_pre", "T_post"):
        if ffw[name] is not None and not inversion:
            raise ConfigError(f"{key}.{name}", "applies to mode = 'stable_inversion' only")
    if inversion:
        if cfg["reference"]["type"] != "polynomial":
            raise ConfigError(
                "reference.type",
                "mode = 'stable_inversion' needs a rest-to-rest 'polynomial' reference, "
                f"got {cfg['reference']['type']!r}",
            )
        if ffw["table_rate"] is not None or ffw["learning"] is not None:
            which = "table_rate" if ffw["table_rate"] is not None else "learning"
            raise ConfigError(f"{key}.{which}", "does not apply to mode = 'stable_inversion'")
    lam = ffw["output_lambda"]
    if lam is None:
        return
    if cfg.get("model") is not None or kind != "velocity":
        raise ConfigError(
            f"{key}.output_lambda",
            "applies to the torsional preset's velocity output only (no [model] section, "
            "feedback relative_degree 1)",
        )
    if lam == 1.0:
        raise ConfigError(f"{key}.output_lambda", "must be != 1 (no relative degree at 1), got 1")
    if lam > 1.0 and not inversion:
        raise ConfigError(
            f"{key}.output_lambda",
            f"{lam:g} > 1 gives a non-minimum-phase output: the forward servo-constraints "
            "diverge on it; use mode = 'stable_inversion'",
        )


def stable_inversion_ffw(f: dict, nominal: Any, ref: Any, cfg: dict) -> FeedforwardTable:
    """Feedforward mode ``stable_inversion``: the pre-actuated table of the bounded inverse.

    Parameters
    ----------
    f : dict
        The ``controller.feedforward`` section.
    nominal : MultibodyModel
        The nominal model (its output may be non-minimum phase).
    ref : PolynomialTransition
        The rest-to-rest reference of that output.
    cfg : dict
        The resolved experiment config (rate, duration, bench delay).

    Returns
    -------
    FeedforwardTable
        Read one bench delay ahead, extended at rest to the run's end; with attributes
        ``reference`` (the inverse model's ``phi1'``, the feedback's reference), ``t_pre``
        (where the run starts before ``t0``) and ``truncation``.

    Raises
    ------
    ConfigError
        If the boundary value problem cannot be built or solved.
    """
    rate = float(cfg["rate"])
    try:
        si = StableInversionFeedforward(
            nominal, ref, 1.0 / rate, t0=ref.t0, tf=ref.tf, method=f["method"],
            t_pre=f["T_pre"], t_post=f["T_post"], tol=f["tol"], max_iter=f["max_iter"],
        )  # fmt: skip
        traj = si.solve()
    except NewtonFailure as exc:
        raise ConfigError(
            "controller.feedforward", f"the stable inversion cannot be solved: {exc}"
        ) from None
    except (InconsistentInitialValues, ValueError) as exc:
        raise ConfigError("controller.feedforward", f"stable inversion: {exc}") from None
    t_end = float(cfg["duration"]) + 2.0 / rate
    table, collocated = collocated_plan(
        traj,
        t_end=max(t_end, float(traj.t[-1] + traj.dt)),
        advance=int(cfg["bench"].get("delay") or 0),
        interpolation=f["interpolation"],
    )
    table.reference = collocated
    table.m = ref.m
    table.t_pre = float(ref.t0 - traj.t[0])  # the run starts there (Simulator.run t_pre)
    table.truncation = si.truncation
    return table
