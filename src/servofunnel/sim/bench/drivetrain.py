"""The bench's true drive train: the motor rotor on a compliant hub, and cogging torque.

The paper's model (and the feedforward's nominal model) has two flywheels; the torque acts
on flywheel 1, whose inertia ``I1`` was identified with the direct-drive motor attached.
A real direct drive differs from that in two ways this module models physically:

* **Rotor on a compliant hub (a third mass).** The motor rotor (inertia
  ``I_r = r I1``) is joined to flywheel 1 (``(1 - r) I1``) through a hub, clamping set or
  shaft coupling of finite stiffness ``k_c`` and damping ``d_c``. Below the coupling's
  natural frequency rotor and flywheel move together and the plant is the paper's
  (``I_r + I1f = I1``); above it the drive accelerates the rotor alone, so the feedback's
  effective gain rises by up to ``1 / r`` at high frequency (the sampled high-gain
  instability the paper describes needs exactly that). Torsionally compliant couplings
  and clamping hubs between a torque motor and its load have natural frequencies of some
  100 Hz (manufacturers' coupling data give torsional stiffnesses of 10^3..10^5 N m/rad
  for this size); the encoder sits on the motor (``"rotor"``, the usual built-in encoder of
  a torque motor) or on flywheel 1 (``"flywheel"``, the paper's "angular encoders").
* **Cogging (position-dependent torque ripple).** The permanent magnets of a slotted
  motor produce a torque ``-A sin(N phi)`` on the rotor, ``N`` periods per revolution
  (the least common multiple of slot and pole numbers; a few hundred for a direct drive),
  mean zero over one period; amplitudes are about 0.5-2 % of the rated torque.

:func:`drive_train_model` returns a :class:`~servofunnel.core.model.MultibodyModel` with
every value a symbolic parameter, so one compiled bench serves every value
(only the choice rotor/no rotor and the encoder's place change the structure). The
bearing friction of the drive acts on the driven coordinate (``phi_m`` with a rotor,
else ``phi1``) as a separate :class:`~servofunnel.sim.bench.friction.CoulombFriction`.
"""

from __future__ import annotations

import math
from typing import Literal

import casadi as ca
import numpy as np

from servofunnel.core.model import MultibodyModel
from servofunnel.sim.bench.integrators import BenchError

__all__ = [
    "ENCODER_PLACES",
    "cogging_torque",
    "coupling_frequencies",
    "drive_train_model",
    "hub_parameters",
]

ENCODER_PLACES: tuple[str, str] = ("flywheel", "rotor")
"""Where the velocity is measured: on flywheel 1 or on the motor rotor."""


def _value(name: str, value: float, *, low: float, strict: bool, high: float | None = None):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise BenchError(f"drive train: {name} must be a number, got {value!r}") from None
    bad = not math.isfinite(v) or (v <= low if strict else v < low)
    if high is not None and v >= high:
        bad = True
    if bad:
        rng = f"{'>' if strict else '>='} {low:g}" + (f" and < {high:g}" if high else "")
        raise BenchError(f"drive train: {name} must be finite and {rng}, got {value!r}")
    return v


def hub_parameters(I1: float, rotor_fraction: float, hub_hz: float, hub_zeta: float):
    """Hub stiffness and damping for a coupling natural frequency and damping ratio.

    The coupling's two-body frequency (rotor against flywheel 1, shaft to flywheel 2
    ignored): ``k_c = (2 pi f)^2 mu``, ``d_c = 2 zeta sqrt(k_c mu)`` with the reduced
    inertia ``mu = I_r I1f / (I_r + I1f) = r (1 - r) I1``.

    Parameters
    ----------
    I1 : float
        Identified inertia of the driven side, kg m^2 (> 0).
    rotor_fraction : float
        ``r = I_r / I1``, ``0 < r < 1``.
    hub_hz : float
        Coupling natural frequency, Hz (> 0).
    hub_zeta : float
        Coupling damping ratio (>= 0).

    Returns
    -------
    tuple of float
        ``(k_c in N m/rad, d_c in N m s/rad)``.
    """
    I1 = _value("I1", I1, low=0, strict=True)
    r = _value("rotor_fraction", rotor_fraction, low=0, strict=True, high=1.0)
    f = _value("hub_hz", hub_hz, low=0, strict=True)
    z = _value("hub_zeta", hub_zeta, low=0, strict=False)
    mu = r * (1.0 - r) * I1
    kc = (2.0 * math.pi * f) ** 2 * mu
    return kc, 2.0 * z * math.sqrt(kc * mu)


def coupling_frequencies(I_r: float, I1f: float, I2: float, k_c: float, k: float):
    """Closed-form natural frequencies (Hz) of the undamped free-free three-mass chain.

    For inertias ``I_r, I1f, I2`` joined by springs ``k_c`` and ``k`` the non-zero
    ``w^2`` solve ``w^4 - b w^2 + c = 0`` with ``b = k_c (1/I_r + 1/I1f) + k (1/I1f + 1/I2)``
    and ``c = k_c k (I_r + I1f + I2) / (I_r I1f I2)``.

    Parameters
    ----------
    I_r : float
        Rotor inertia, kg m^2 (> 0).
    I1f : float
        Inertia of flywheel 1 alone (without the rotor), kg m^2 (> 0).
    I2 : float
        Inertia of flywheel 2, kg m^2 (> 0).
    k_c : float
        Hub stiffness between rotor and flywheel 1, N m/rad (> 0).
    k : float
        Shaft stiffness between the flywheels, N m/rad (> 0).

    Returns
    -------
    tuple of float
        ``(f_low, f_high)`` in Hz.
    """
    b = k_c * (1 / I_r + 1 / I1f) + k * (1 / I1f + 1 / I2)
    c = k_c * k * (I_r + I1f + I2) / (I_r * I1f * I2)
    disc = math.sqrt(b * b - 4 * c)
    w2 = sorted(((b - disc) / 2, (b + disc) / 2))
    return tuple(math.sqrt(x) / (2 * math.pi) for x in w2)


def drive_train_model(
    I1: float = 0.136,
    I2: float = 0.12,
    k: float = 33.6,
    d: float = 0.016,
    *,
    rotor_fraction: float = 0.0,
    hub_stiffness: float = 0.0,
    hub_damping: float = 0.0,
    cog_amplitude: float = 0.0,
    cog_periods: float = 1.0,
    encoder: Literal["flywheel", "rotor"] = "flywheel",
) -> MultibodyModel:
    """The true drive train: two flywheels, optionally a rotor on a hub, and cogging.

    Parameters
    ----------
    I1, I2, k, d : float
        The paper's parameters: ``I1`` is the identified inertia of the driven side
        (rotor and flywheel 1 together), kg m^2 (> 0); ``I2`` kg m^2 (> 0); shaft
        ``k`` N m/rad (> 0), ``d`` N m s/rad (>= 0).
    rotor_fraction : float
        ``r = I_r / I1`` in ``[0, 1)``; 0 (default): no separate rotor, the paper's two
        masses, coordinates ``(phi1, phi2)``; otherwise coordinates ``(phi_m, phi1, phi2)``
        with the torque and the cogging on ``phi_m``.
    hub_stiffness, hub_damping : float
        ``k_c`` (N m/rad, > 0 with a rotor) and ``d_c`` (N m s/rad, >= 0) of the hub
        (see :func:`hub_parameters`).
    cog_amplitude : float
        Cogging amplitude ``A``, N m (>= 0); torque ``-A sin(N phi)`` on the driven
        coordinate.
    cog_periods : float
        ``N``, cogging periods per revolution (> 0).
    encoder : {"flywheel", "rotor"}
        Output ``y``: the velocity of flywheel 1 (``phi1_dot``) or of the rotor
        (``phi_m_dot``, only with a rotor).

    Returns
    -------
    MultibodyModel
        Parameters (symbols with the given defaults) ``I1, I2, k, d, A_cog, N_cog`` and,
        with a rotor, ``r, k_c, d_c``; input ``torque``.

    Raises
    ------
    BenchError
        For a value out of its range or an unknown encoder place.
    """
    vals = {
        "I1": _value("I1", I1, low=0, strict=True),
        "I2": _value("I2", I2, low=0, strict=True),
        "k": _value("k", k, low=0, strict=True),
        "d": _value("d", d, low=0, strict=False),
        "A_cog": _value("cog_amplitude", cog_amplitude, low=0, strict=False),
        "N_cog": _value("cog_periods", cog_periods, low=0, strict=True),
    }
    r = _value("rotor_fraction", rotor_fraction, low=0, strict=False, high=1.0)
    if encoder not in ENCODER_PLACES:
        raise BenchError(f"drive train: encoder must be one of {ENCODER_PLACES}, got {encoder!r}")
    rotor = r > 0
    if not rotor and encoder == "rotor":
        raise BenchError("drive train: encoder 'rotor' needs rotor_fraction > 0")
    if rotor:
        vals["r"] = r
        vals["k_c"] = _value("hub_stiffness", hub_stiffness, low=0, strict=True)
        vals["d_c"] = _value("hub_damping", hub_damping, low=0, strict=False)
    sym = {name: ca.SX.sym(name) for name in vals}
    n = 3 if rotor else 2
    q, v, u = ca.SX.sym("phi", n), ca.SX.sym("phi_dot", n), ca.SX.sym("torque")
    i1, i2 = n - 2, n - 1  # flywheel 1, flywheel 2
    shaft = sym["k"] * (q[i1] - q[i2]) + sym["d"] * (v[i1] - v[i2])
    cog = -sym["A_cog"] * ca.sin(sym["N_cog"] * q[0])
    if rotor:
        hub = sym["k_c"] * (q[0] - q[1]) + sym["d_c"] * (v[0] - v[1])
        M = ca.diag(ca.vertcat(sym["r"] * sym["I1"], (1 - sym["r"]) * sym["I1"], sym["I2"]))
        f = ca.vertcat(-hub + cog, hub - shaft, shaft)
        B = ca.vertcat(1, 0, 0)
        names = ("phi_m", "phi1", "phi2")
    else:
        M = ca.diag(ca.vertcat(sym["I1"], sym["I2"]))
        f = ca.vertcat(-shaft + cog, shaft)
        B = ca.vertcat(1, 0)
        names = ("phi1", "phi2")
    out = 0 if encoder == "rotor" else i1
    return MultibodyModel(
        q,
        v,
        u,
        M,
        f,
        B,
        v[out],
        params=[(sym[name], value) for name, value in vals.items()],
        name="drive_train",
        coordinate_names=names,
        input_names=("torque",),
        output_names=(f"{names[out]}_dot",),
    )


def cogging_torque(model: MultibodyModel, phi: np.ndarray, p=None) -> np.ndarray:
    """The cogging torque on the driven coordinate at angles ``phi`` (rest of the state 0).

    Parameters
    ----------
    model : MultibodyModel
        From :func:`drive_train_model`.
    phi : array_like
        Angles of the driven coordinate, rad.
    p : array_like, optional
        Parameter vector (default the model's).

    Returns
    -------
    numpy.ndarray
        ``f_0`` at each angle (the generalised force on the driven coordinate), N m.
    """
    p = model.p_default if p is None else np.asarray(p, dtype=float)
    s = model.sym
    fq = ca.Function("f", [s.q, s.v, s.p], [model.f])
    out = []
    for a in np.atleast_1d(phi):
        qq = np.zeros(model.n)
        qq[:] = a  # all coordinates at the same angle: no spring torque
        out.append(float(fq(qq, np.zeros(model.n), p)[0]))
    return np.array(out)
