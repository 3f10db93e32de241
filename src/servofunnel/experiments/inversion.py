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

import numpy as np

from servofunnel.config.schema import ConfigError
from servofunnel.core.feedforward import (
    FeedforwardTable,
    InconsistentInitialValues,
    NewtonFailure,
    StableInversionFeedforward,
)
from servofunnel.core.feedforward.collocated import collocated_plan
from servofunnel.experiments.custom import build_model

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


def _measured_coordinate(cfg: dict, nominal: Any) -> int | None:
    """The coordinate whose velocity the bench measures (``None``: another output).

    The torsional preset measures ``phi1'``; a custom bench measures its model's output,
    which is a coordinate's velocity if ``h(q, v) = v[c]`` (checked at two random points).
    """
    if cfg.get("model") is None:
        return 0
    bench_model = build_model(cfg["model"])
    if bench_model.n_out != 1 or bench_model.n != nominal.n:
        return None
    h, p = bench_model.functions["h"], bench_model.p_default
    rng = np.random.default_rng(0)
    points = [(rng.normal(size=nominal.n), rng.normal(size=nominal.n)) for _ in range(2)]
    for c in range(nominal.n):
        if all(abs(float(h(q, v, p)) - v[c]) <= 1e-12 * (1 + abs(v[c])) for q, v in points):
            return c
    return None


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
        ``reference`` (the run's and the feedback's reference: the inverse model's
        velocity of the measured coordinate, ``phi1'`` on the torsional preset or
        ``bench.sensor_coordinate`` on a custom bench with an encoder; the output's own
        reference on a custom bench with the ideal sensor), ``t_pre``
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
    coordinate = _measured_coordinate(cfg, nominal)
    table, collocated = collocated_plan(
        traj,
        coordinate=0 if coordinate is None else coordinate,
        t_end=max(t_end, float(traj.t[-1] + traj.dt)),
        advance=int(cfg["bench"].get("delay") or 0),
        interpolation=f["interpolation"],
    )
    if coordinate is None and cfg["controller"]["feedback"] is not None:
        raise ConfigError(
            "controller.feedback",
            "with mode = 'stable_inversion' the feedback needs a minimum-phase measurement: "
            "a bench model whose output is a coordinate's velocity (e.g. [model.params] "
            "output = 'joint_velocity'), the feedforward's nominal output in "
            "[controller.feedforward.model]",
        )
    table.reference = ref if coordinate is None else collocated
    table.m = ref.m
    table.t_pre = float(ref.t0 - traj.t[0])  # the run starts there (Simulator.run t_pre)
    table.truncation = si.truncation
    return table
