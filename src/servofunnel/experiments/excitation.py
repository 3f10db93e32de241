"""Excitation signals in experiment files, and the open-loop command ``u_k = s(t_k)``.

The identification experiments (``excite_*.toml``, :mod:`servofunnel.ident`) drive the
bench with a known command. :class:`OpenLoopInput` is a controller of the common protocol
(:class:`~servofunnel.core.protocols.Controller`) whose output ignores the measurement: in
simulation its block reads the command from the exogenous data (computed on the sampling
grid before the run), in the real-time loop :meth:`~OpenLoopInput.step` evaluates the
signal at ``t_k``. It logs ``y_ref = 0`` (no output is tracked, so ``e = y``) and ``u``.

:data:`SIGNAL_SECTIONS` are the schema entries of the excitation signals (``sine``,
``multisine``, ``chirp``, ``spline``), usable as ``[reference]`` types and as the
``[controller.open_loop]`` command (:data:`OPEN_LOOP`); :data:`SIGNAL_BUILDERS` build them.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

from servofunnel.config.schema import ConfigError, Field, ListOf, Section, Variant
from servofunnel.core.blocks import SampleBlock, make_block
from servofunnel.core.protocols import Controller
from servofunnel.core.reference import (
    ChirpReference,
    ConstantReference,
    MultisineReference,
    Reference,
    ReferenceValueError,
    SineReference,
    SplineReference,
)

__all__ = ["OPEN_LOOP", "SIGNAL_BUILDERS", "SIGNAL_SECTIONS", "OpenLoopInput", "build_signal"]

SIGNAL_SECTIONS: dict[str, Section] = {
    "sine": Section(
        {
            "amplitude": Field(float, 1.0, doc="amplitude"),
            "frequency_hz": Field(float, 1.0, gt=0, doc="Hz"),
            "phase": Field(float, 0.0, doc="rad"),
            "offset": Field(float, 0.0, doc="constant added"),
        },
        doc="offset + amplitude sin(2 pi f t + phase) (servofunnel.core.reference.SineReference)",
    ),
    "multisine": Section(
        {
            "f_min": Field(float, 0.2, gt=0, doc="Hz, lowest line"),
            "f_max": Field(float, 20.0, gt=0, doc="Hz, highest line"),
            "lines": Field(int, 20, ge=1, le=2000, doc="number of lines"),
            "amplitude": Field(float, 0.1, doc="amplitude of every line"),
            "spacing": Field(str, "log", choices=("log", "linear"), doc="spacing of the lines"),
            "period": Field(
                float, None, gt=0, doc="s: lines rounded to multiples of 1/period (periodic)"
            ),
            "offset": Field(float, 0.0, doc="constant added"),
        },
        doc="flat multisine with Schroeder phases (MultisineReference.schroeder)",
    ),
    "chirp": Section(
        {
            "amplitude": Field(float, 1.0, doc="amplitude"),
            "f0": Field(float, 0.1, ge=0, doc="Hz at the start"),
            "f1": Field(float, 10.0, ge=0, doc="Hz at the end"),
            "duration": Field(float, 10.0, gt=0, doc="s, length of the sweep"),
            "t0": Field(float, 0.0, ge=0, doc="s, start of the sweep (offset before and after)"),
            "offset": Field(float, 0.0, doc="constant added"),
        },
        doc="linear chirp (servofunnel.core.reference.ChirpReference)",
    ),
    "spline": Section(
        {
            "times": Field(ListOf(float, 2, 400), doc="s, strictly increasing"),
            "values": Field(ListOf(float, 2, 400), doc="values at the times"),
            "smoothness": Field(int, 2, ge=1, le=3, doc="degree 2 s + 1, C^s at the ends"),
        },
        doc="smooth spline through points, constant outside (SplineReference)",
    ),
}


_RAW: dict[str, Callable[[dict], Reference]] = {}


def _wrap(fn: Callable[[dict], Reference], kind: str) -> Callable[[dict], Reference]:
    _RAW[kind] = fn

    def build(r: dict) -> Reference:
        try:
            return fn(r)
        except ReferenceValueError as exc:
            raise ConfigError("reference", str(exc)) from None

    return build


SIGNAL_BUILDERS: dict[str, Callable[[dict], Reference]] = {
    "sine": _wrap(
        lambda r: SineReference(r["amplitude"], r["frequency_hz"], r["phase"], r["offset"]), "sine"
    ),
    "multisine": _wrap(
        lambda r: MultisineReference.schroeder(
            r["f_min"],
            r["f_max"],
            r["lines"],
            r["amplitude"],
            spacing=r["spacing"],
            offset=r["offset"],
            period=r["period"],
        ),
        "multisine",
    ),
    "chirp": _wrap(
        lambda r: ChirpReference(
            r["amplitude"], r["f0"], r["f1"], r["duration"], t0=r["t0"], offset=r["offset"]
        ),
        "chirp",
    ),
    "spline": _wrap(lambda r: SplineReference(r["times"], r["values"], r["smoothness"]), "spline"),
}
"""Signal ``type`` -> builder from its resolved ``[reference]`` section."""

OPEN_LOOP = Variant(
    "type",
    {**SIGNAL_SECTIONS, "constant": Section({"value": Field(float, 0.0)}, doc="constant command")},
    optional=True,
    doc="open-loop command u(t) in input units (excitation for identification; "
    "excludes feedforward and feedback)",
)


def build_signal(section: dict) -> Reference:
    """The signal of a resolved ``[controller.open_loop]`` (or reference) section.

    Parameters
    ----------
    section : dict
        With ``type`` one of :data:`SIGNAL_SECTIONS` or ``constant``.

    Raises
    ------
    ConfigError
        If the values do not make a signal (e.g. ``f_min > f_max``).
    """
    if section["type"] == "constant":
        return ConstantReference(section["value"])
    try:
        return _RAW[section["type"]](section)
    except ReferenceValueError as exc:
        raise ConfigError("controller.open_loop", str(exc)) from None


class OpenLoopInput(Controller):
    """Apply the values of a signal as the command, open loop.

    Parameters
    ----------
    signal : Reference
        ``u(t)`` in the actuator's input units, one output (``m = 1``) per input.

    Raises
    ------
    TypeError
        If ``signal`` is not a :class:`~servofunnel.core.reference.Reference`.
    """

    def __init__(self, signal: Reference):
        if not isinstance(signal, Reference):
            raise TypeError(
                f"OpenLoopInput.signal must be a Reference, got {type(signal).__name__}"
            )
        self.signal = signal
        self.m = signal.m
        self.reference = ConstantReference(np.zeros(self.m))
        self.log_names = (
            ("y_ref", "u")
            if self.m == 1
            else tuple([f"y_ref[{i}]" for i in range(self.m)] + [f"u[{i}]" for i in range(self.m)])
        )
        self._last = {"y_ref": np.zeros(self.m), "u": np.zeros(self.m)}

    def __repr__(self) -> str:
        return f"OpenLoopInput({self.signal!r})"

    def reset(self, t0: float = 0.0, dt: float | None = None) -> None:
        """Nothing to reset (the command depends on ``t`` only).

        Parameters
        ----------
        t0 : float, default 0.0
            Start time of the run in s (unused).
        dt : float, optional
            Sampling period in s (unused).
        """
        self._last["u"][:] = 0.0

    def step(self, t: float, y: np.ndarray) -> np.ndarray:
        """Return ``u(t)``; the measurement ``y`` is ignored.

        Parameters
        ----------
        t : float
            Sample instant in s.
        y : numpy.ndarray
            Measurement (unused).
        """
        self._last["u"][:] = self.signal(float(t))
        return self._last["u"]

    @property
    def last(self) -> dict[str, np.ndarray]:
        """``y_ref`` (zeros) and ``u`` of the last step."""
        return self._last

    def sample_block(self, dt: float) -> SampleBlock:
        """The command as a block: ``out = w_k``, the signal precomputed on the grid.

        Parameters
        ----------
        dt : float
            Sampling period in s (unused: the grid comes with the run).
        """
        m = self.m
        signal = self.signal

        def body(t, x, inp, w, p):
            return ca.SX(0, 1), w, ca.vertcat(ca.SX.zeros(m), w)

        def exogenous(t_grid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
            return np.asarray(signal(t_grid), dtype=float).reshape(len(t_grid), m)

        return make_block(
            "open_loop",
            n_x=0,
            n_in=m,
            n_w=m,
            n_p=0,
            body=body,
            log_names=self.log_names,
            exogenous=exogenous,
        )
