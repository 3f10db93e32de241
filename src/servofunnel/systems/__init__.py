"""Ready-made models: the paper's torsional oscillator and a mass-spring chain."""

from .chain import chain_flat_input, chain_flat_state, mass_spring_chain
from .torsional import TORSIONAL_NOMINAL, torsional_oscillator, torsional_reduced_linear

__all__ = [
    "TORSIONAL_NOMINAL",
    "chain_flat_input",
    "chain_flat_state",
    "mass_spring_chain",
    "torsional_oscillator",
    "torsional_reduced_linear",
]
