"""Ready-made models: the paper's torsional oscillator and a mass-spring chain."""

from servofunnel.core.systems.chain import chain_flat_input, chain_flat_state, mass_spring_chain
from servofunnel.core.systems.torsional import (
    TORSIONAL_NOMINAL,
    torsional_oscillator,
    torsional_reduced_linear,
)

__all__ = [
    "TORSIONAL_NOMINAL",
    "chain_flat_input",
    "chain_flat_state",
    "mass_spring_chain",
    "torsional_oscillator",
    "torsional_reduced_linear",
]
