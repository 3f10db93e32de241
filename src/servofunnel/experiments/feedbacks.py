"""The feedback controllers and funnels an experiment file can name, by type.

:data:`FEEDBACKS` maps ``controller.feedback.type`` and :data:`FUNNELS` maps
``funnel.type`` to their builders (the registries :mod:`~servofunnel.experiments.build`
uses); a new kind is one schema entry and one entry here.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from servofunnel.config.schema import ConfigError
from servofunnel.core.feedback import (
    ConstantFunnel,
    ExponentialFunnel,
    FunnelController,
    HigherOrderFunnelController,
    SampledFunnelController,
    sampled_funnel_design,
)
from servofunnel.core.protocols import Controller
from servofunnel.core.reference import Reference
from servofunnel.errors import UserError

__all__ = ["FEEDBACKS", "FUNNELS", "build_feedback"]


FUNNELS: dict[str, Callable[[dict], Any]] = {
    "exponential": lambda f: ExponentialFunnel(f["s"], f["q"], f["c"]),
    "constant": lambda f: ConstantFunnel(f["c"]),
}
"""Funnel ``type`` -> builder from the resolved ``funnel`` table."""


def _bandwidth(fb: dict) -> float:
    return math.inf if fb["bandwidth"] is None else fb["bandwidth"]


def _funnel_fb(fb: dict, ref: Reference, funnel: Any) -> Controller:
    return FunnelController(ref, funnel, on_boundary=fb["on_boundary"], max_gain=fb["max_gain"])


def _funnel_r_fb(fb: dict, ref: Reference, funnel: Any) -> Controller:
    return HigherOrderFunnelController(
        ref,
        funnel,
        relative_degree=fb["relative_degree"],
        bandwidth=_bandwidth(fb),
        scale=fb["scale"],
        on_boundary=fb["on_boundary"],
        max_gain=fb["max_gain"],
    )


def _sampled_fb(fb: dict, ref: Reference, funnel: Any) -> Controller:
    d = fb["design"]
    design = None
    if d is not None:
        design = sampled_funnel_design(d["kappa0"], d["g_min"], d["g_max"], funnel, fb["lam"])
    try:
        return SampledFunnelController(
            ref,
            funnel,
            lam=fb["lam"],
            beta=fb["beta"],
            design=design,
            relative_degree=fb["relative_degree"],
            bandwidth=_bandwidth(fb),
            on_tau_violation=d["on_tau_violation"] if d is not None else "warn",
            on_boundary=fb["on_boundary"],
            max_gain=fb["max_gain"],
        )
    except UserError as exc:
        path = "controller.feedback.design" if d is not None else "controller.feedback"
        raise ConfigError(path, str(exc)) from None


FEEDBACKS: dict[str, Callable[[dict, Reference, Any], Controller]] = {
    "funnel": _funnel_fb,
    "funnel_r": _funnel_r_fb,
    "sampled_funnel": _sampled_fb,
}
"""Feedback ``type`` -> builder ``(section, reference, funnel) -> controller``."""


def build_feedback(fb: dict, ref: Reference) -> Controller:
    """The feedback of a resolved ``controller.feedback`` section.

    Parameters
    ----------
    fb : dict
        The section.
    ref : Reference
        The reference it tracks.
    """
    return FEEDBACKS[fb["type"]](fb, ref, FUNNELS[fb["funnel"]["type"]](fb["funnel"]))
