"""Ready-made benches: the paper's torsional oscillator as a documented digital twin.

The paper gives the plant parameters but not the friction level, actuator constant,
encoder resolution, velocity filter, delays, noise or input limits (SPEC section 9).
:func:`torsional_bench` models each of them explicitly. Every value it uses is listed in
``Bench.description`` with its unit and its *source*:

* ``"paper"``: stated in the paper;
* ``"inferred: ..."``: derived from the paper's data, with the reasoning (a hypothesis);
* ``"assumed: ..."``: a physically plausible choice with its reason;
* ``"override"``: set by the caller.

None of the assumed values was tuned to reproduce the paper's outcomes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from servofunnel.core.blocks import SampleBlock
from servofunnel.core.model import MultibodyModel
from servofunnel.core.systems import torsional_oscillator
from servofunnel.sim.bench.actuator import Actuator
from servofunnel.sim.bench.friction import CoulombFriction
from servofunnel.sim.bench.integrators import BenchError
from servofunnel.sim.bench.plant import Plant
from servofunnel.sim.bench.sensors import EncoderVelocitySensor, IdealSensor, LowPassFilter

__all__ = ["TORSIONAL_DEFAULTS", "Bench", "torsional_bench"]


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
    """

    model: MultibodyModel
    plant: Plant
    actuator: Actuator
    sensor: IdealSensor | EncoderVelocitySensor
    description: dict[str, dict[str, Any]] = field(default_factory=dict)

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
        return (
            self.sensor.sample_block(dt, self.model, self.plant.p),
            self.actuator.sample_block(dt, ns, self.model.m),
            self.plant.sample_block(dt, ns),
        )


_CURRENT_LOOP_HZ = 1000.0

#: name -> (default value, unit, source) of every value of :func:`torsional_bench`.
TORSIONAL_DEFAULTS: dict[str, tuple[Any, str, str]] = {
    "I1": (0.136, "kg m^2", "paper"),
    "I2": (0.12, "kg m^2", "paper"),
    "k": (33.6, "N m/rad", "paper"),
    "d": (0.016, "N m s/rad", "paper"),
    "gain": (
        12.5,
        "N m per input unit",
        "inferred: hypothesis 1/f_act = 1/0.08 of the best feedforward tuning P_ffw5 "
        "(SPEC section 9), exact only if P_ffw5 is an exact motor-constant compensation",
    ),
    "saturation": (
        10.0,
        "input units",
        "assumed: +-10 V analog command range of a standard servo amplifier "
        "(+-125 N m with the gain, the peak torque class of a mid-size direct-drive motor)",
    ),
    "lag": (
        1.0 / (2.0 * math.pi * _CURRENT_LOOP_HZ),
        "s",
        "assumed: first-order current loop with about 1 kHz closed-loop bandwidth, typical "
        "of PWM servo amplifiers (time constant 1/(2 pi 1 kHz))",
    ),
    "delay": (
        1,
        "samples",
        "assumed: computation delay of a sampled real-time loop; the command computed from "
        "the measurement at t_k is written to the amplifier at the start of the next period",
    ),
    "Fc": (
        2.0,
        "N m",
        "inferred: hypothesis f_fric/f_act = 0.16/0.08 of P_ffw5 (SPEC section 9); Coulomb "
        "friction on phi1 (actuator bearing), direction opposite to the motion",
    ),
    "Fs": (
        2.0,
        "N m",
        "assumed: breakaway level = Coulomb level (pure Coulomb friction as modelled in the "
        "paper; no breakaway data)",
    ),
    "vs": (
        0.01,
        "rad/s",
        "assumed: Stribeck velocity in the middle of the 1e-3..1e-1 range reported for "
        "lubricated bearings (no effect while Fs = Fc)",
    ),
    "viscous": (
        0.0,
        "N m s/rad",
        "assumed: no bearing viscous friction identified; the shaft damping d is in the model",
    ),
    # the paper: angular encoders plus filtering give the velocity (SPEC section 7)
    "sensor": ("encoder", "-", "paper"),
    "counts_per_rev": (
        10000.0,
        "counts/rev",
        "assumed: 2500-line incremental optical encoder with 4x quadrature decoding, a common "
        "servo-motor encoder (resolution not given in the paper)",
    ),
    "filter": (
        "first_order",
        "-",
        "assumed: first-order low-pass on the differentiated angle, the simplest filter of a "
        "drive's velocity estimate (filter not given in the paper)",
    ),
    "cutoff_hz": (
        100.0,
        "Hz",
        "assumed: a decade and more above the 3.6 Hz torsional mode (phase lag about 2 deg "
        "there), 5x below the Nyquist frequency of the 1 kHz loop",
    ),
    "noise_std": (
        0.01,
        "rad/s",
        "assumed: velocity error from about 1 us sampling jitter at |v| = 4 pi rad/s "
        "(4 pi * 1e-6 / 1e-3 s = 0.013 rad/s at 1 kHz), modelled as white noise",
    ),
    "method": ("rk4", "-", "assumed: classical Runge-Kutta, exact to about 1e-10 at 1-2 kHz"),
    "substeps": (
        4,
        "per sample",
        "assumed: resolves friction stop/breakaway to a quarter sample; rk4 error far below "
        "the sensor resolution",
    ),
}


def torsional_bench(**overrides: Any) -> Bench:
    """The paper's torsional oscillator with a documented actuator, friction and sensor chain.

    Parameters
    ----------
    **overrides
        Any key of :data:`TORSIONAL_DEFAULTS`: the true plant parameters ``I1, I2, k, d``;
        actuator ``gain, saturation`` (``None``: unlimited), ``lag`` (``None``: ideal),
        ``delay``; friction on ``phi1`` ``Fc, Fs, vs, viscous`` (``Fc=0`` and ``Fs=0``:
        frictionless, no friction element); sensor ``sensor`` (``"encoder"`` or
        ``"ideal"``), ``counts_per_rev``, ``filter`` (``"first_order"``, ``"butter2"``,
        ``"none"``), ``cutoff_hz``, ``noise_std``; plant ``method``, ``substeps``.
        ``Fs`` defaults to the (possibly overridden) ``Fc`` unless given.

    Returns
    -------
    Bench
        With ``description[name] = {"value", "unit", "source"}`` for every key;
        overridden values have source ``"override"``.

    Raises
    ------
    BenchError
        For an unknown key or a value out of its component's range.
    """
    unknown = sorted(set(overrides) - set(TORSIONAL_DEFAULTS))
    if unknown:
        raise BenchError(
            f"torsional_bench: unknown key(s) {unknown}; known: {sorted(TORSIONAL_DEFAULTS)}"
        )
    values = {k: v[0] for k, v in TORSIONAL_DEFAULTS.items()}
    values.update(overrides)
    if "Fc" in overrides and "Fs" not in overrides:
        values["Fs"] = values["Fc"]
    description: dict[str, dict[str, Any]] = {}
    for k, (_, unit, source) in TORSIONAL_DEFAULTS.items():
        src = source
        if k in overrides:
            src = "override"
        elif k == "Fs" and "Fc" in overrides:
            src = "override (follows Fc)"
        description[k] = {"value": values[k], "unit": unit, "source": src}

    try:
        model = torsional_oscillator(values["I1"], values["I2"], values["k"], values["d"])
    except ValueError as exc:
        raise BenchError(f"torsional_bench: {exc}") from exc
    friction = ()
    if values["Fc"] != 0 or values["Fs"] != 0:
        friction = (
            CoulombFriction(
                "phi1", Fc=values["Fc"], Fs=values["Fs"], vs=values["vs"], viscous=values["viscous"]
            ),
        )
    plant = Plant(model, friction=friction, method=values["method"], substeps=values["substeps"])
    actuator = Actuator(
        gain=values["gain"],
        saturation=values["saturation"],
        lag=values["lag"],
        delay=values["delay"],
    )
    kind = values["sensor"]
    if kind == "encoder":
        sensor: IdealSensor | EncoderVelocitySensor = EncoderVelocitySensor(
            coordinate="phi1",
            counts_per_rev=values["counts_per_rev"],
            filter=LowPassFilter(values["filter"], values["cutoff_hz"]),
            noise_std=values["noise_std"],
        )
    elif kind == "ideal":
        sensor = IdealSensor(noise_std=values["noise_std"])
        for k in ("counts_per_rev", "filter", "cutoff_hz"):  # not part of an ideal sensor
            description.pop(k)
    else:
        raise BenchError(f"torsional_bench: sensor must be 'encoder' or 'ideal', got {kind!r}")
    return Bench(
        model=model, plant=plant, actuator=actuator, sensor=sensor, description=description
    )
