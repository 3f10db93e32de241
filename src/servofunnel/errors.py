"""Error types shared across layers.

``UserError`` marks mistakes in what a user supplied (a config field out of range, an
unknown key, an inconsistent initial value): the CLI prints its message as one line and
exits with status 2. Every other exception is a bug or an environment failure.
"""

from __future__ import annotations

__all__ = ["ModelError", "UserError"]


class UserError(ValueError):
    """A problem with user input; its message names the field and the accepted values."""


class ModelError(UserError):
    """A model definition is inconsistent (shape, symmetry, definiteness, names, values)."""
