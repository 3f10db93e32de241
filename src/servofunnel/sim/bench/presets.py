"""Ready-made benches: the paper's torsional oscillator as a documented digital twin.

The paper gives the plant parameters but not the friction level, actuator constant,
encoder resolution, velocity filter, delays, noise or input limits.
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
from typing import Any

from servofunnel.core.systems import torsional_oscillator
from servofunnel.sim.bench.actuator import Actuator
from servofunnel.sim.bench.bench import MAX_OMEGA_H, Bench  # re-exported: presets build it
from servofunnel.sim.bench.drivetrain import coupling_frequencies, drive_train_model, hub_parameters
from servofunnel.sim.bench.friction import CoulombFriction
from servofunnel.sim.bench.integrators import BenchError
from servofunnel.sim.bench.plant import Plant
from servofunnel.sim.bench.sensors import EncoderVelocitySensor, IdealSensor, LowPassFilter

__all__ = ["DRIVE_TRAIN_DEFAULTS", "MAX_OMEGA_H", "TORSIONAL_DEFAULTS", "Bench", "torsional_bench"]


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
        "(not in the paper), exact only if P_ffw5 is an exact motor-constant compensation",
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
        "inferred: hypothesis f_fric/f_act = 0.16/0.08 of P_ffw5 (not in the paper); Coulomb "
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
    # the paper: angular encoders plus filtering give the velocity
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


#: name -> (value, unit, reason) of the drive-train elements beyond the paper's model
#: (:mod:`servofunnel.sim.bench.drivetrain`) and the second-order current loop; all off by
#: default, so :func:`torsional_bench` without them is the documented twin. Each is a
#: hypothesis a direct-drive bench plausibly has; its reason is in the third entry.
DRIVE_TRAIN_DEFAULTS: dict[str, tuple[Any, str, str]] = {
    "rotor_fraction": (
        0.0,
        "I_r / I1",
        "hypothesis: the motor rotor is a separate inertia on a compliant hub (off: 0); a "
        "direct-drive rotor is typically 10-50 % of a small test bench's driven inertia",
    ),
    "hub_hz": (
        300.0,
        "Hz",
        "hypothesis: natural frequency of rotor against flywheel 1 through a clamping hub or "
        "shaft coupling (couplings of this size: 10^3..10^5 N m/rad, some 100 Hz here)",
    ),
    "hub_zeta": (
        0.05,
        "-",
        "hypothesis: damping ratio of a steel hub or coupling (metal couplings 0.01-0.1)",
    ),
    "encoder": (
        "flywheel",
        "-",
        "hypothesis: the velocity is measured on flywheel 1 ('flywheel') or by the motor's "
        "built-in encoder on the rotor ('rotor'); matters only with a rotor",
    ),
    "cog_amplitude": (
        0.0,
        "N m",
        "hypothesis: cogging torque -A sin(N phi) of a slotted permanent-magnet direct drive "
        "(off: 0), typically 0.5-2 % of the rated torque",
    ),
    "cog_periods": (
        96.0,
        "per rev",
        "hypothesis: cogging periods per revolution = lcm(slots, poles), a few hundred for "
        "a direct drive (96: e.g. 48 slots, 32 poles)",
    ),
    "current_loop_hz": (
        None,
        "Hz",
        "hypothesis: the current loop as a second-order system (bandwidth, resonance) "
        "instead of the first-order lag (off: None); PI current loops of servo amplifiers "
        "have 0.5-3 kHz bandwidth",
    ),
    "current_loop_zeta": (
        0.7,
        "-",
        "hypothesis: damping ratio of the second-order current loop (< 0.707: resonance)",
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
        ``Fs`` defaults to the (possibly overridden) ``Fc`` unless given. Beyond the
        paper's model, any key of :data:`DRIVE_TRAIN_DEFAULTS`: a motor rotor on a
        compliant hub (``rotor_fraction > 0``, ``hub_hz``, ``hub_zeta``, ``encoder``;
        friction then acts on the rotor ``phi_m``), cogging (``cog_amplitude > 0``,
        ``cog_periods``), a second-order current loop (``current_loop_hz``,
        ``current_loop_zeta``, replacing ``lag``).

    Returns
    -------
    Bench
        With ``description[name] = {"value", "unit", "source"}`` for every key of
        :data:`TORSIONAL_DEFAULTS` and every active drive-train element; overridden
        values have source ``"override"``.

    Raises
    ------
    BenchError
        For an unknown key or a value out of its component's range.
    """
    known = {**TORSIONAL_DEFAULTS, **DRIVE_TRAIN_DEFAULTS}
    unknown = sorted(set(overrides) - set(known))
    if unknown:
        raise BenchError(f"torsional_bench: unknown key(s) {unknown}; known: {sorted(known)}")
    values = {k: v[0] for k, v in known.items()}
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
    rotor = float(values["rotor_fraction"]) > 0
    cl = values["current_loop_hz"] is not None
    active = {
        "rotor_fraction": rotor,
        "hub_hz": rotor,
        "hub_zeta": rotor,
        "encoder": rotor,
        "cog_amplitude": values["cog_amplitude"] != 0,
        "cog_periods": values["cog_amplitude"] != 0,
        "current_loop_hz": cl,
        "current_loop_zeta": cl,
    }
    for k, (_, unit, source) in DRIVE_TRAIN_DEFAULTS.items():
        if active[k]:
            src = "override" if k in overrides else source
            description[k] = {"value": values[k], "unit": unit, "source": src}
    if cl:
        description.pop("lag")

    fastest = None
    try:
        if rotor or active["cog_amplitude"]:
            kc = dc = 0.0
            if rotor:
                kc, dc = hub_parameters(
                    values["I1"], values["rotor_fraction"], values["hub_hz"], values["hub_zeta"]
                )
                r = float(values["rotor_fraction"])
                fastest = coupling_frequencies(
                    r * values["I1"], (1 - r) * values["I1"], values["I2"], kc, values["k"]
                )[1]
            model = drive_train_model(
                values["I1"],
                values["I2"],
                values["k"],
                values["d"],
                rotor_fraction=values["rotor_fraction"],
                hub_stiffness=kc,
                hub_damping=dc,
                cog_amplitude=values["cog_amplitude"],
                cog_periods=values["cog_periods"],
                encoder=values["encoder"] if rotor else "flywheel",
            )
        else:
            model = torsional_oscillator(values["I1"], values["I2"], values["k"], values["d"])
    except ValueError as exc:
        raise BenchError(f"torsional_bench: {exc}") from exc
    driven = model.coordinate_names[0]  # phi_m with a rotor, else phi1
    friction = ()
    if values["Fc"] != 0 or values["Fs"] != 0:
        friction = (
            CoulombFriction(
                driven, Fc=values["Fc"], Fs=values["Fs"], vs=values["vs"], viscous=values["viscous"]
            ),
        )
    plant = Plant(model, friction=friction, method=values["method"], substeps=values["substeps"])
    actuator = Actuator(
        gain=values["gain"],
        saturation=values["saturation"],
        lag=None if cl else values["lag"],
        delay=values["delay"],
        current_loop=(values["current_loop_hz"], values["current_loop_zeta"]) if cl else None,
    )
    kind = values["sensor"]
    if kind == "encoder":
        sensor: IdealSensor | EncoderVelocitySensor = EncoderVelocitySensor(
            coordinate="phi_m" if rotor and values["encoder"] == "rotor" else "phi1",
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
        model=model,
        plant=plant,
        actuator=actuator,
        sensor=sensor,
        description=description,
        fastest_mode_hz=fastest,
    )
