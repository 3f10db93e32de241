"""The simulated test bench (digital twin): plant, friction, actuator, sensors, presets.

Each component describes its update over one sampling period as a symbolic
:class:`~servofunnel.core.blocks.SampleBlock` (``fn(t, x, inp, w, p) -> (x_next, out, log)``);
the simulator (:mod:`servofunnel.sim.simulator`) composes the sensor, actuator and plant blocks of a
:class:`Bench` with a controller into one compiled sample map.

* :class:`Plant` - the true model integrated with fixed-substep explicit Runge-Kutta
  (:mod:`~servofunnel.sim.bench.integrators`), with stick-slip :class:`CoulombFriction`;
* :class:`Actuator` - delay, saturation, gain, first-order lag;
* :class:`IdealSensor`, :class:`EncoderVelocitySensor` with :class:`LowPassFilter`;
* :func:`torsional_bench` - the paper's bench with every unpublished value documented.
"""

from servofunnel.sim.bench.actuator import Actuator
from servofunnel.sim.bench.bench import Bench
from servofunnel.sim.bench.friction import CoulombFriction
from servofunnel.sim.bench.integrators import (
    EULER,
    HEUN,
    METHODS,
    RK3,
    RK4,
    BenchError,
    ButcherTable,
    butcher_table,
)
from servofunnel.sim.bench.plant import Plant
from servofunnel.sim.bench.presets import TORSIONAL_DEFAULTS, torsional_bench
from servofunnel.sim.bench.sensors import EncoderVelocitySensor, IdealSensor, LowPassFilter

__all__ = [
    "EULER",
    "HEUN",
    "METHODS",
    "RK3",
    "RK4",
    "TORSIONAL_DEFAULTS",
    "Actuator",
    "Bench",
    "BenchError",
    "ButcherTable",
    "CoulombFriction",
    "EncoderVelocitySensor",
    "IdealSensor",
    "LowPassFilter",
    "Plant",
    "butcher_table",
    "torsional_bench",
]
