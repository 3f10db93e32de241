"""Feedback controllers: funnel functions and the funnel controller.

* :mod:`.funnel`: funnel functions ``psi(t)`` (the paper's exponential funnel and its
  parameter sets, constant and user-defined funnels);
* :mod:`.controller`: the funnel controller for relative degree one (the paper's);
* :mod:`.higher_order`: the funnel controller of any relative degree (Berger et al. 2021), with
  measured or observer-estimated output derivatives (:class:`HigherOrderFunnelController`;
  ``FunnelControllerR`` is its deprecated name);
* :mod:`.sampled`: the sampled-data (zero-order-hold) funnel controller (Lanza et al.) and its
  design helper.
"""

from servofunnel.core.controller import FunnelError, FunnelViolation
from servofunnel.core.feedback.controller import FunnelController, funnel_law
from servofunnel.core.feedback.funnel import (
    PAPER_FUNNELS,
    CallableFunnel,
    ConstantFunnel,
    ExponentialFunnel,
    Funnel,
    paper_funnel,
)
from servofunnel.core.feedback.higher_order import (
    DerivativeObserver,
    ErrorVariableViolation,
    FunnelControllerR,
    HigherOrderFunnelController,
    error_variables,
    funnel_alpha,
)
from servofunnel.core.feedback.sampled import (
    SampledFunnelController,
    SampledFunnelDesign,
    SamplingTimeError,
    SamplingTimeWarning,
    sampled_funnel_design,
)
from servofunnel.core.feedback.tuning import (
    FunnelProposal,
    TuningTry,
    derivative_noise,
    propose_funnel,
)

__all__ = [
    "PAPER_FUNNELS",
    "CallableFunnel",
    "ConstantFunnel",
    "DerivativeObserver",
    "ErrorVariableViolation",
    "ExponentialFunnel",
    "Funnel",
    "FunnelController",
    "FunnelControllerR",
    "FunnelError",
    "FunnelProposal",
    "FunnelViolation",
    "HigherOrderFunnelController",
    "SampledFunnelController",
    "SampledFunnelDesign",
    "SamplingTimeError",
    "SamplingTimeWarning",
    "TuningTry",
    "derivative_noise",
    "error_variables",
    "funnel_alpha",
    "funnel_law",
    "paper_funnel",
    "propose_funnel",
    "sampled_funnel_design",
]
