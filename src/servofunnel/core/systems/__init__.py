"""Ready-made models: the paper's torsional oscillator, a mass-spring chain, planar cranes."""

from servofunnel.core.systems.chain import chain_flat_input, chain_flat_state, mass_spring_chain
from servofunnel.core.systems.crane import cart_pendulum_crane, planar_crane, planar_crane_flat
from servofunnel.core.systems.torsional import (
    TORSIONAL_NOMINAL,
    torsional_oscillator,
    torsional_reduced_linear,
)

__all__ = [
    "TORSIONAL_NOMINAL",
    "cart_pendulum_crane",
    "chain_flat_input",
    "chain_flat_state",
    "mass_spring_chain",
    "planar_crane",
    "planar_crane_flat",
    "torsional_oscillator",
    "torsional_reduced_linear",
]
