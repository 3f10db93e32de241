"""servofunnel: funnel feedback control with servo-constraint feedforward.

Output tracking control of underactuated multibody systems: a funnel feedback
controller combined with a feedforward computed from servo-constraints (an inverse-model
DAE solved one implicit-Euler/Newton step per control period).

The package is arranged by layer (``docs/architecture.md``); a module imports only from its
own layer or below:

1. :mod:`servofunnel.core` - models, references, controllers, feedforward (no I/O);
2. :mod:`servofunnel.sim` - the digital twin, the sampled-data simulator, results, metrics;
3. :mod:`servofunnel.config` - the declarative schema framework for TOML files;
4. :mod:`servofunnel.experiments` - experiment files and building a run from one;
5. :mod:`servofunnel.rt`, :mod:`servofunnel.studies` - the real-time loop and studies;
6. :mod:`servofunnel.paper` - the paper's findings, reproduction and report;
7. :mod:`servofunnel.cli` - the command line.

Importing this package loads the core; the simulation names below (``simulate``,
``torsional_bench``, ...) load the simulator on first use.
"""

__version__ = "0.1.0"

from servofunnel import _legacy
from servofunnel._lazy import lazy_exports
from servofunnel.core.controller import (
    MeasurementError,
    NonFiniteMeasurement,
    NonFiniteOutput,
    RelativeDegreeWarning,
    SampledController,
)
from servofunnel.core.feedback import (
    ConstantFunnel,
    ExponentialFunnel,
    FunnelController,
    FunnelControllerR,
    FunnelViolation,
    HigherOrderFunnelController,
    SampledFunnelController,
    paper_funnel,
    propose_funnel,
    sampled_funnel_design,
)
from servofunnel.core.feedforward import (
    FeedforwardTable,
    HeldInputFeedforward,
    IllPosedOutput,
    InconsistentInitialValues,
    LearningFeedforward,
    NewtonFailure,
    ServoConstraintFeedforward,
    StableInversionFeedforward,
    UnstableZeroDynamics,
)
from servofunnel.core.linear import LinearSystem
from servofunnel.core.model import ModelError, MultibodyModel
from servofunnel.core.normal_form import byrnes_isidori
from servofunnel.core.protocols import Controller, Feedforward, FeedforwardLookup
from servofunnel.core.reference import (
    CallableReference,
    ChirpReference,
    ConstantReference,
    MultisineReference,
    PolynomialTransition,
    Reference,
    SineReference,
    SplineReference,
    paper_reference,
)
from servofunnel.core.systems import (
    mass_spring_chain,
    three_mass_chain,
    torsional_oscillator,
    torsional_reduced_linear,
)
from servofunnel.core.twodof import TwoDOFController
from servofunnel.errors import UserError

_legacy.install()

_SIM = {
    "simulate": "servofunnel.sim.simulator",
    "Simulator": "servofunnel.sim.simulator",
    "BenchTwin": "servofunnel.sim.twin",
    "Result": "servofunnel.sim.results",
    "Bench": "servofunnel.sim.bench",
    "torsional_bench": "servofunnel.sim.bench",
    "identify": "servofunnel.ident",
    "export_controller": "servofunnel.export",
}
__getattr__, __dir__ = lazy_exports(__name__, _SIM, globals())

__all__ = [
    "Bench",
    "BenchTwin",
    "CallableReference",
    "ChirpReference",
    "ConstantFunnel",
    "ConstantReference",
    "Controller",
    "ExponentialFunnel",
    "Feedforward",
    "FeedforwardLookup",
    "FeedforwardTable",
    "FunnelController",
    "FunnelControllerR",
    "FunnelViolation",
    "HeldInputFeedforward",
    "HigherOrderFunnelController",
    "IllPosedOutput",
    "InconsistentInitialValues",
    "LearningFeedforward",
    "LinearSystem",
    "MeasurementError",
    "ModelError",
    "MultibodyModel",
    "MultisineReference",
    "NewtonFailure",
    "NonFiniteMeasurement",
    "NonFiniteOutput",
    "PolynomialTransition",
    "Reference",
    "RelativeDegreeWarning",
    "Result",
    "SampledController",
    "SampledFunnelController",
    "ServoConstraintFeedforward",
    "Simulator",
    "SineReference",
    "SplineReference",
    "StableInversionFeedforward",
    "TwoDOFController",
    "UnstableZeroDynamics",
    "UserError",
    "__version__",
    "byrnes_isidori",
    "export_controller",
    "identify",
    "mass_spring_chain",
    "paper_funnel",
    "paper_reference",
    "propose_funnel",
    "sampled_funnel_design",
    "simulate",
    "three_mass_chain",
    "torsional_bench",
    "torsional_oscillator",
    "torsional_reduced_linear",
]
