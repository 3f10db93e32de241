"""Ready-made models: the paper's torsional oscillator, mass-spring chains, planar cranes,
non-minimum-phase examples (relocated-output oscillator, passive-joint arm)."""

from servofunnel.core.systems.chain import chain_flat_input, chain_flat_state, mass_spring_chain
from servofunnel.core.systems.crane import cart_pendulum_crane, planar_crane, planar_crane_flat
from servofunnel.core.systems.nonminimum import (
    ARM_NOMINAL,
    arm_tip_angle,
    passive_joint_arm,
    torsional_relocated,
)
from servofunnel.core.systems.three_mass import three_mass_chain
from servofunnel.core.systems.torsional import (
    TORSIONAL_NOMINAL,
    torsional_oscillator,
    torsional_reduced_linear,
)

__all__ = [
    "ARM_NOMINAL",
    "TORSIONAL_NOMINAL",
    "arm_tip_angle",
    "cart_pendulum_crane",
    "chain_flat_input",
    "chain_flat_state",
    "mass_spring_chain",
    "passive_joint_arm",
    "planar_crane",
    "planar_crane_flat",
    "three_mass_chain",
    "torsional_oscillator",
    "torsional_reduced_linear",
    "torsional_relocated",
]
