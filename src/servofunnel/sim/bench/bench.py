"""A simulated bench: the true model, its plant, actuator and sensor, and each value's source.

:class:`Bench` is what the simulator, the real-time twin and the studies take; ready-made
benches (the paper's torsional oscillator) are built in :mod:`~servofunnel.sim.bench.presets`,
benches of one's own in code or in an experiment file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from servofunnel.core.blocks import SampleBlock
from servofunnel.core.model import MultibodyModel
from servofunnel.sim.bench.actuator import Actuator
from servofunnel.sim.bench.integrators import BenchError
from servofunnel.sim.bench.plant import Plant
from servofunnel.sim.bench.sensors import EncoderVelocitySensor, IdealSensor

__all__ = ["MAX_OMEGA_H", "Bench"]

MAX_OMEGA_H = 0.6
"""Largest ``w h`` (fastest plant mode times rk4 substep) a bench accepts: the rk4 phase
error per substep is then below ``(w h)^5 / 120 = 6e-4`` rad."""


@dataclass(frozen=True)
class Bench:
    """A simulated bench: true model, plant, actuator, sensor, and where each value came from.

    Attributes
    ----------
    model : MultibodyModel
        The true plant model (its default parameters are the true values).
    plant : Plant
        Integration and friction of the true plant.
    actuator : Actuator
        Delay, saturation, gain and lag between controller and plant.
    sensor : IdealSensor or EncoderVelocitySensor
        The measurement chain.
    description : dict
        ``{name: {"value": ..., "unit": ..., "source": ...}}`` for every value used.
    fastest_mode_hz : float or None
        Highest natural frequency of the true plant if it is far above the torsional
        mode (a stiff hub); :meth:`blocks` refuses a substep too long for it.
    """

    model: MultibodyModel
    plant: Plant
    actuator: Actuator
    sensor: IdealSensor | EncoderVelocitySensor
    description: dict[str, dict[str, Any]] = field(default_factory=dict)
    fastest_mode_hz: float | None = None

    def blocks(
        self, dt: float, substeps: int | None = None
    ) -> tuple[SampleBlock, SampleBlock, SampleBlock]:
        """Return ``(sensor_block, actuator_block, plant_block)`` for sampling period ``dt``.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0).
        substeps : int, optional
            Plant substeps per period (default ``plant.substeps``); the actuator delivers
            one torque per substep.
        """
        ns = self.plant.substeps if substeps is None else substeps
        if self.fastest_mode_hz is not None:
            wh = 2.0 * math.pi * self.fastest_mode_hz * dt / ns
            if wh > MAX_OMEGA_H:
                need = math.ceil(2.0 * math.pi * self.fastest_mode_hz * dt / MAX_OMEGA_H)
                raise BenchError(
                    f"substeps: {ns} per {dt:g} s sample is too coarse for the "
                    f"{self.fastest_mode_hz:.0f} Hz hub mode (w h = {wh:.2f} > {MAX_OMEGA_H}); "
                    f"need >= {need}"
                )
        return (
            self.sensor.sample_block(dt, self.model, self.plant.p),
            self.actuator.sample_block(dt, ns, self.model.m),
            self.plant.sample_block(dt, ns),
        )
