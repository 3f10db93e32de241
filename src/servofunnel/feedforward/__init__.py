"""Feedforward control from servo-constraints (inverse-model DAE, Newton per step).

:class:`ServoConstraintFeedforward` solves the servo-constraint DAE by implicit Euler or
BDF2 with a compiled Newton driver, online (one step per control period) or offline
(:meth:`~ServoConstraintFeedforward.solve` into a :class:`FeedforwardTrajectory`);
:class:`FeedforwardTable` reads an offline solution as a lookup table.
"""

from .servo import (
    FeedforwardTrajectory,
    InconsistentInitialValues,
    NewtonFailure,
    ServoConstraintFeedforward,
)
from .table import FeedforwardTable

__all__ = [
    "FeedforwardTable",
    "FeedforwardTrajectory",
    "InconsistentInitialValues",
    "NewtonFailure",
    "ServoConstraintFeedforward",
]
