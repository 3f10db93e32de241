"""servofunnel: funnel feedback control with servo-constraint feedforward.

Output tracking control of underactuated multibody systems: a funnel feedback
controller combined with a feedforward computed from servo-constraints (an inverse-model
DAE solved one implicit-Euler/Newton step per control period).

Layers (see ``docs/architecture.md``): core numerics (``model``, ``normal_form``,
``reference``, ``feedback``, ``feedforward``, ``combined``, ``systems``), bench and
simulation (``bench``, ``sim``, ``results``, ``metrics``), experiments, applications
(``reproduce``, ``rt``, ``studies``) and the CLI. Importing this package loads the core
only; import the upper layers explicitly.
"""

__version__ = "0.1.0"

from .combined import TwoDOFController
from .control import Controller
from .errors import UserError
from .feedback import (
    ConstantFunnel,
    ExponentialFunnel,
    FunnelController,
    FunnelViolation,
    paper_funnel,
)
from .feedforward import (
    FeedforwardTable,
    InconsistentInitialValues,
    NewtonFailure,
    ServoConstraintFeedforward,
)
from .model import LinearSystem, ModelError, MultibodyModel
from .normal_form import byrnes_isidori
from .reference import (
    CallableReference,
    ConstantReference,
    PolynomialTransition,
    Reference,
    paper_reference,
)
from .systems import mass_spring_chain, torsional_oscillator, torsional_reduced_linear

__all__ = [
    "CallableReference",
    "ConstantFunnel",
    "ConstantReference",
    "Controller",
    "ExponentialFunnel",
    "FeedforwardTable",
    "FunnelController",
    "FunnelViolation",
    "InconsistentInitialValues",
    "LinearSystem",
    "ModelError",
    "MultibodyModel",
    "NewtonFailure",
    "PolynomialTransition",
    "Reference",
    "ServoConstraintFeedforward",
    "TwoDOFController",
    "UserError",
    "__version__",
    "byrnes_isidori",
    "mass_spring_chain",
    "paper_funnel",
    "paper_reference",
    "torsional_oscillator",
    "torsional_reduced_linear",
]
