"""servofunnel: funnel feedback control with servo-constraint feedforward.

Output tracking control of underactuated multibody systems: a funnel feedback
controller combined with a feedforward computed from servo-constraints (an inverse-model
DAE solved one implicit-Euler/Newton step per control period).
"""

from .model import ModelError, MultibodyModel

__version__ = "0.1.0"

__all__ = ["ModelError", "MultibodyModel", "__version__"]
