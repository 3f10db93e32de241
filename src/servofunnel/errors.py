"""Error types shared across layers.

``UserError`` marks mistakes in what a user supplied (a config field out of range, an
unknown key, an inconsistent initial value): the CLI prints its message as one line and
exits with status 2. Every other exception is a bug or an environment failure.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["ModelError", "UserError", "finite_number", "positive_number"]


class UserError(ValueError):
    """A problem with user input; its message names the field and the accepted values."""


class ModelError(UserError):
    """A model definition is inconsistent (shape, symmetry, definiteness, names, values)."""


def finite_number(value: Any, name: str, error: type[Exception] = UserError) -> float:
    """``value`` as a finite float, else ``error`` with a one-line message naming ``name``.

    Parameters
    ----------
    value : object
        The value to check.
    name : str
        Its name in the message (a field, ``Class.argument``, ...).
    error : type of Exception, optional
        The exception raised (default :class:`UserError`).

    Returns
    -------
    float
        ``float(value)``.

    Raises
    ------
    Exception
        Of class ``error``: "<name> must be a real number, got ..." if ``value`` is not a
        number, "<name> must be finite, got ..." if it is NaN or infinite.
    """
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise error(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise error(f"{name} must be finite, got {v}")
    return v


def positive_number(value: Any, name: str, error: type[Exception] = UserError) -> float:
    """``value`` as a finite float > 0, else ``error`` with a one-line message naming ``name``.

    Parameters
    ----------
    value : object
        The value to check.
    name : str
        Its name in the message.
    error : type of Exception, optional
        The exception raised (default :class:`UserError`).

    Returns
    -------
    float
        ``float(value)``.

    Raises
    ------
    Exception
        Of class ``error``: "<name> must be finite and > 0, got ..." if ``value`` is not a
        number, NaN, infinite, zero or negative.
    """
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise error(f"{name} must be finite and > 0, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise error(f"{name} must be finite and > 0, got {v}")
    return v
