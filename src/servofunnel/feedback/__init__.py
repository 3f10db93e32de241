"""Feedback controllers: funnel functions and the funnel controller.

* :mod:`.funnel`: funnel functions ``psi(t)`` (the paper's exponential funnel and its
  parameter sets, constant and user-defined funnels);
* :mod:`.controller`: the funnel controller for relative degree one (SPEC section 4).
"""

from .controller import FunnelController, FunnelViolation, funnel_law
from .funnel import (
    PAPER_FUNNELS,
    CallableFunnel,
    ConstantFunnel,
    ExponentialFunnel,
    Funnel,
    FunnelError,
    paper_funnel,
)

__all__ = [
    "PAPER_FUNNELS",
    "CallableFunnel",
    "ConstantFunnel",
    "ExponentialFunnel",
    "Funnel",
    "FunnelController",
    "FunnelError",
    "FunnelViolation",
    "funnel_law",
    "paper_funnel",
]
