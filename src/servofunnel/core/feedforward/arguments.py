"""Validation of the feedforward solvers' arguments (one line naming the value and range)."""

from __future__ import annotations

import math

import numpy as np

from servofunnel.core.model import ModelError, MultibodyModel

__all__ = ["check_parameters", "check_square", "positive"]


def positive(value, name: str) -> float:
    """``value`` as a finite float > 0, else ``ValueError`` naming ``name``.

    Parameters
    ----------
    value : float
        The value.
    name : str
        Its name in the message.
    """
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {x}")
    return x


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
