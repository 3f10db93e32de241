"""Feedforward control from servo-constraints (inverse-model DAE, Newton per step).

:class:`ServoConstraintFeedforward` solves the servo-constraint DAE by implicit Euler or
BDF2 with a compiled Newton driver, online (one step per control period) or offline
(:meth:`~ServoConstraintFeedforward.solve` into a :class:`FeedforwardTrajectory`), and
refuses outputs whose relative degree is not defined along the solution
(:class:`IllPosedOutput`);
:class:`FeedforwardTable` reads an offline solution as a lookup table;
:class:`HeldInputFeedforward` computes the value to hold over each sample: at relative
degree 1 the one that lands the continuous nominal model on the reference, above it the
continuous inverse input at the sample's midpoint (held tracking error ``O(dt^2)``);
:class:`StableInversionFeedforward` solves the servo-constraints of a non-minimum-phase
output as a boundary value problem with pre-actuation;
:class:`LearningFeedforward` learns the tuning factors ``f_act``, ``f_fric`` online (RLS),
safeguarded by a funnel feedback.
"""

from servofunnel.core.feedforward.held import HeldInputFeedforward
from servofunnel.core.feedforward.initial_values import InconsistentInitialValues
from servofunnel.core.feedforward.learning import (
    LEARNING_LOG_NAMES,
    LearningError,
    LearningFeedforward,
)
from servofunnel.core.feedforward.newton import NewtonFailure
from servofunnel.core.feedforward.residual import IllPosedOutput
from servofunnel.core.feedforward.servo import ServoConstraintFeedforward
from servofunnel.core.feedforward.stable_inversion import StableInversionFeedforward
from servofunnel.core.feedforward.table import FeedforwardTable
from servofunnel.core.feedforward.trajectory import FeedforwardTrajectory
from servofunnel.core.feedforward.wellposed import UnstableZeroDynamics

__all__ = [
    "LEARNING_LOG_NAMES",
    "FeedforwardTable",
    "FeedforwardTrajectory",
    "HeldInputFeedforward",
    "IllPosedOutput",
    "InconsistentInitialValues",
    "LearningError",
    "LearningFeedforward",
    "NewtonFailure",
    "ServoConstraintFeedforward",
    "StableInversionFeedforward",
    "UnstableZeroDynamics",
]
