"""Validation of the feedforward solvers' arguments (one line naming the value and range)."""

from __future__ import annotations

import math

import numpy as np

from servofunnel.core.model import ModelError, MultibodyModel
from servofunnel.errors import positive_number

__all__ = ["check_parameters", "check_square", "grid_steps", "positive"]


def positive(value, name: str) -> float:
    """``value`` as a finite float > 0, else ``ValueError`` naming ``name``.

    Parameters
    ----------
    value : float
        The value.
    name : str
        Its name in the message.
    """
    return positive_number(value, name, ValueError)


def grid_steps(t_end, t0: float, dt: float) -> int:
    """The number of steps ``N`` with ``t0 + N dt = t_end``, else ``ValueError``.

    Parameters
    ----------
    t_end : float
        The last grid point asked for.
    t0 : float
        The grid's first point, s.
    dt : float
        Its step, s (> 0).

    Returns
    -------
    int
        ``N >= 0``.

    Raises
    ------
    ValueError
        If ``t_end`` is not finite, before ``t0``, or off the grid by more than
        ``1e-9 max(1, |t_end|)``; the message names ``t0`` and ``dt``.
    """
    t_end = float(t_end)
    N = round((t_end - t0) / dt) if math.isfinite(t_end) else -1
    if N < 0 or abs(t0 + N * dt - t_end) > 1e-9 * max(1.0, abs(t_end)):
        raise ValueError(
            f"t_end must be a grid point t0 + N dt >= t0 (t0 = {t0}, dt = {dt}), got {t_end}"
        )
    return N


def check_square(model: MultibodyModel, reference) -> None:
    """Raise ``ValueError`` unless ``model`` has as many outputs as inputs and the
    reference as many components.

    Parameters
    ----------
    model : MultibodyModel
        The model.
    reference : servofunnel.core.reference.Reference
        The reference.
    """
    if model.n_out != model.m:
        raise ValueError(
            f"model {model.name}: servo-constraints need as many outputs as inputs, "
            f"got n_out = {model.n_out}, m = {model.m}"
        )
    if getattr(reference, "m", None) != model.m:
        raise ValueError(
            f"reference must have m = {model.m} components (model {model.name}), "
            f"got {getattr(reference, 'm', None)}"
        )


def check_parameters(model: MultibodyModel, p) -> np.ndarray:
    """``p`` validated like the model's own values (finite; ``M(q0)`` positive definite).

    A parameter that makes ``M(q0)`` indefinite is named: each parameter whose return to
    its default value restores a positive definite ``M(q0)`` is reported.

    Parameters
    ----------
    model : MultibodyModel
        The model.
    p : array_like or None
        The parameter vector (``None``: the defaults).

    Returns
    -------
    numpy.ndarray
        A copy of the validated vector.

    Raises
    ------
    ModelError
        On a wrong length, a non-number, a non-finite entry (named) or an indefinite mass
        matrix (the responsible parameters named).
    """
    if p is None:
        return model.p_default.copy()
    try:
        pv = np.asarray(p, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ModelError(
            f"parameter vector p of model {model.name} must hold {model.p_default.size} "
            f"numbers ({list(model.param_names)}), got {p!r}"
        ) from None
    pv = model._p(pv).copy()
    for name, val in zip(model.param_names, pv, strict=True):
        if not math.isfinite(val):
            raise ModelError(f"parameter {name} of model {model.name} must be finite, got {val}")
    try:
        model.check_mass_matrix(model.q0, pv)
    except ModelError as exc:
        culprits = []
        for i, name in enumerate(model.param_names):
            if pv[i] == model.p_default[i]:
                continue
            trial = pv.copy()
            trial[i] = model.p_default[i]
            try:
                model.check_mass_matrix(model.q0, trial)
            except ModelError:
                continue
            culprits.append(f"{name} = {pv[i]:g}")
        who = f" (caused by {', '.join(culprits)})" if culprits else ""
        raise ModelError(f"invalid parameter vector p{who}: {exc}") from None
    return pv
