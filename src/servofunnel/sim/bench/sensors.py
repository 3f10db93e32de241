"""Sensors of the simulated bench: ideal output, or encoder + differentiation + filter.

Each sensor builds a :class:`~servofunnel.core.blocks.SampleBlock` whose ``inp`` is the true
plant state ``[q; v]`` at ``t_k`` (before integration over the next period) and whose
``out`` is the measurement ``y_k`` (``model.n_out`` entries). Noise is white Gaussian,
drawn before the run by the block's ``exogenous(t_grid, rng)`` as standard normal numbers
(``w``) and scaled by ``noise_std`` from ``p``: the same seed gives the same noise, and
the noise level can be swept without recompiling. A sensor built with ``noise_std = 0``
draws nothing (its ``w`` is zero: the numbers would be multiplied by 0).

:class:`IdealSensor`
    ``y_k = h(q_k, v_k) + noise_std * w_k``.

:class:`EncoderVelocitySensor`
    The paper's bench measures angles with encoders and obtains the velocity by filtering
    (resolution and filter unpublished). Per sample:

    1. **quantise**: ``c_k = floor(q_i(t_k) * cpr / (2 pi))`` counts. ``floor`` models an
       incremental encoder's counter: the count is the number of line edges passed, so
       the reading changes exactly when an edge is crossed and the angle error lies in
       ``[0, 1)`` count (a ``round`` quantiser would centre it in ``[-1/2, 1/2)``; the
       difference cancels in the velocity, which only sees count increments);
    2. **differentiate**: ``r_k = (c_k - c_{k-1}) * 2 pi / (cpr * dt)`` (backward
       difference; state: the previous count). The first sample after start has no
       previous count and gives ``r_0 = 0`` (a drive's velocity estimate right after
       enabling); from ``k = 1`` on the backward difference applies;
    3. **filter**: a :class:`LowPassFilter` on ``r_k``;
    4. **noise**: ``+ noise_std * w_k``.

    The block logs ``r_k`` (raw velocity before the filter).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from servofunnel.core.blocks import SampleBlock, cached_function, make_block
from servofunnel.core.model import MultibodyModel
from servofunnel.core.protocols import expand_names
from servofunnel.sim.bench.integrators import BenchError
from servofunnel.sim.bench.plant import _positive_dt

__all__ = ["EncoderVelocitySensor", "IdealSensor", "LowPassFilter"]

# EncoderVelocitySensor.resolve by (output function h, its default parameters, coordinate
# names, coordinate): the check evaluates h at three states, once per model
_RESOLVED: dict[tuple, int] = {}


def _nonneg(owner: str, name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise BenchError(f"{owner}.{name} must be a number, got {value!r}") from None
    if not np.isfinite(value) or value < 0:
        raise BenchError(f"{owner}.{name} must be finite and >= 0, got {value}")
    return value


def _normal(n: int, std: float = 1.0):
    """Standard normal numbers ``(N, n)`` for the noise; zeros (none drawn) if ``std == 0``.

    The block multiplies them by its ``noise_std``: when that is 0 the numbers do not
    matter, and drawing them took a tenth of a warm run.
    """

    def exogenous(t_grid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if std == 0.0:
            return np.zeros((len(t_grid), n))
        return rng.standard_normal((len(t_grid), n))

    return exogenous


def _normal_into(n: int, std: float):
    """:func:`_normal` written into the block's columns of a run's exogenous array.

    Drawn in place when those columns are one contiguous block (the simulator stores ``W``
    signal-major, so one noise column is), else drawn and copied; the same numbers in the
    same order either way.
    """
    draw = _normal(n, std)

    def exogenous_into(t_grid: np.ndarray, rng: np.random.Generator, out: np.ndarray) -> None:
        if std == 0.0:
            out[...] = 0.0
        elif out.dtype == np.float64 and out.flags.c_contiguous and out.flags.writeable:
            rng.standard_normal(out=out)
        else:
            out[...] = draw(t_grid, rng)

    return exogenous_into


def _model_p(model: MultibodyModel, p) -> np.ndarray:
    if p is None:
        return model.p_default.copy()
    pv = np.asarray(p, dtype=float).reshape(-1)
    if pv.shape != model.p_default.shape:
        raise BenchError(
            f"sensor model parameters must have {model.p_default.size} entries "
            f"({list(model.param_names)}), got {pv.size}"
        )
    return pv


class LowPassFilter:
    """A discrete low-pass filter for the sampled raw velocity.

    Parameters
    ----------
    kind : {"first_order", "butter2", "none"}
        ``first_order``: exponential smoothing ``y_k = a y_{k-1} + (1 - a) r_k`` with
        ``a = exp(-2 pi f_c dt)``. This is the exact (step-invariant) discretisation of
        ``1 / (1 + s / (2 pi f_c))`` advanced by one sample, so the raw value just computed
        enters without extra delay (what a drive's digital filter does); unit DC gain, step
        response ``1 - a^(k+1)``.
        ``butter2``: second-order Butterworth by the bilinear transform with pre-warping at
        ``f_c`` (the response at ``f_c`` is exactly ``1/sqrt(2)``, as in the continuous
        filter), direct form II transposed; the design equals
        ``scipy.signal.butter(2, f_c, fs=1/dt)``.
        ``none``: ``y_k = r_k``.
    cutoff_hz : float
        Cutoff frequency in Hz (> 0 and below the Nyquist frequency ``1/(2 dt)``, checked
        when the block is built). Default 100 Hz: a decade and more above the bench's
        torsional mode (3.6 Hz) and the tracking bandwidth, so the phase lag at the mode
        is about 2 degrees, and a factor 5 (10) below the Nyquist frequency of a 1 kHz
        (2 kHz) loop, where the quantisation noise of a differentiated encoder lives.

    Raises
    ------
    BenchError
        On an unknown kind or a non-positive cutoff.
    """

    kinds = ("first_order", "butter2", "none")

    def __init__(self, kind: str = "first_order", cutoff_hz: float = 100.0):
        if kind not in self.kinds:
            raise BenchError(f"LowPassFilter.kind must be one of {list(self.kinds)}, got {kind!r}")
        self.kind = kind
        c = float(cutoff_hz)
        if not np.isfinite(c) or c <= 0:
            raise BenchError(f"LowPassFilter.cutoff_hz must be finite and > 0 Hz, got {cutoff_hz}")
        self.cutoff_hz = c

    @property
    def n_state(self) -> int:
        """Number of filter states."""
        return {"first_order": 1, "butter2": 2, "none": 0}[self.kind]

    def check(self, dt: float) -> None:
        """Raise :class:`BenchError` unless the cutoff lies below the Nyquist frequency.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0); the cutoff must satisfy
            ``cutoff_hz < 1 / (2 dt)`` (not checked for ``kind="none"``).
        """
        if self.kind != "none" and not self.cutoff_hz < 0.5 / dt:
            raise BenchError(
                f"LowPassFilter.cutoff_hz must be below the Nyquist frequency {0.5 / dt:g} Hz "
                f"at dt = {dt:g} s, got {self.cutoff_hz:g}"
            )

    @staticmethod
    def butter2_coefficients(fc, dt):
        """Return ``(b0, b1, b2, a1, a2)`` of the pre-warped bilinear Butterworth filter.

        Works on numbers and CasADi expressions (``fc`` and ``dt`` may be parameter
        symbols).

        Parameters
        ----------
        fc : float or casadi.SX
            Cutoff frequency in Hz.
        dt : float or casadi.SX
            Sampling period in s.

        Returns
        -------
        tuple
            ``(b0, b1, b2, a1, a2)``, numbers or expressions.
        """
        K = (
            1.0 / ca.tan(math.pi * fc * dt)
            if isinstance(fc, ca.SX) or isinstance(dt, ca.SX)
            else 1.0 / math.tan(math.pi * fc * dt)
        )
        r2 = math.sqrt(2.0)
        b0 = 1.0 / (1.0 + r2 * K + K * K)
        return b0, 2.0 * b0, b0, 2.0 * (1.0 - K * K) * b0, (1.0 - r2 * K + K * K) * b0

    def apply(self, z, r, fc, dt):
        """One filter step on symbols: state ``z``, input ``r``, cutoff ``fc`` -> (z_next, y).

        Parameters
        ----------
        z : casadi.SX, shape (n_state,)
            Filter state at the previous sample (``y_{k-1}`` for ``first_order``, the
            two direct-form-II-transposed states for ``butter2``, empty for ``none``).
        r : casadi.SX
            Scalar raw input ``r_k`` at this sample (the raw velocity, rad/s).
        fc : casadi.SX or float
            Cutoff frequency in Hz (> 0, below ``1 / (2 dt)``); may be a parameter symbol.
        dt : float or casadi.SX
            Sampling period in s (> 0); may be a parameter symbol.

        Returns
        -------
        z_next : casadi.SX, shape (n_state,)
            The state after this sample.
        y : casadi.SX
            The filtered output ``y_k``.
        """
        if self.kind == "none":
            return ca.SX(0, 1), r
        if self.kind == "first_order":
            a = ca.exp(-2.0 * math.pi * fc * dt)
            y = a * z[0] + (1.0 - a) * r
            return y, y
        b0, b1, b2, a1, a2 = self.butter2_coefficients(fc, dt)
        y = b0 * r + z[0]
        z0 = b1 * r - a1 * y + z[1]
        z1 = b2 * r - a2 * y
        return ca.vertcat(z0, z1), y

    def coefficients(self, dt: float) -> np.ndarray:
        """The numbers of one filter step at period ``dt`` (what :meth:`step` takes).

        Computed once per run, in the same operations as :meth:`apply` does symbolically
        (the same library functions), so a block that takes them from its parameters
        gives the results of one that computes them every sample, to the bit.

        Parameters
        ----------
        dt : float
            The period (s) they are for; the cutoff must lie below ``1 / (2 dt)``.

        Returns
        -------
        numpy.ndarray
            ``[a, 1 - a]`` with ``a = exp(-2 pi f_c dt)`` (``first_order``),
            ``[D, b1, a1, a2]`` with ``b0 = b2 = 1 / D`` (``butter2``; the step divides by
            ``D`` as the symbolic form did), empty (``none``).
        """
        if self.kind == "none":
            return np.zeros(0)
        # (2 pi dt) f_c, not (2 pi f_c) dt: the association the block had when dt was a
        # constant in its code (CasADi folds the two constants first)
        fc = self.cutoff_hz
        if self.kind == "first_order":
            a = math.exp(-2.0 * math.pi * dt * fc)
            return np.array([a, 1.0 - a])
        # as CasADi simplified the symbolic coefficients: r2 K -> r2 / T, x (1 / D) -> x / D
        T = math.tan(math.pi * dt * fc)
        r2, K = math.sqrt(2.0), 1.0 / T
        D = (1.0 + r2 / T) + K * K
        return np.array([D, 2.0 / D, (2.0 * (1.0 - K * K)) / D, ((1.0 - r2 / T) + K * K) / D])

    def step(self, z, r, c):
        """One filter step with given coefficients ``c`` (:meth:`coefficients`).

        Parameters
        ----------
        z : casadi.SX, shape (n_state,)
            Filter state at the previous sample.
        r : casadi.SX
            Scalar raw input at this sample.
        c : sequence of casadi.SX or float
            The coefficients, as :meth:`coefficients` orders them (may be parameter
            symbols).

        Returns
        -------
        z_next : casadi.SX, shape (n_state,)
            The state after this sample.
        y : casadi.SX
            The filtered output.
        """
        if self.kind == "none":
            return ca.SX(0, 1), r
        if self.kind == "first_order":
            y = c[0] * z[0] + c[1] * r
            return y, y
        D, b1, a1, a2 = (c[i] for i in range(4))
        y = r / D + z[0]
        z0 = b1 * r - a1 * y + z[1]
        z1 = r / D - a2 * y
        return ca.vertcat(z0, z1), y

    def __repr__(self) -> str:
        return f"LowPassFilter({self.kind!r}, cutoff_hz={self.cutoff_hz:g})"


class IdealSensor:
    """The model's output ``h(q, v)`` at the sample instant, plus optional white noise.

    Parameters
    ----------
    noise_std : float
        Standard deviation of additive white Gaussian noise (output units, >= 0).
        Default 0: an exact measurement, the reference case against which the effect
        of a realistic sensor chain is judged.

    Raises
    ------
    BenchError
        If ``noise_std`` is negative or not finite.
    """

    def __init__(self, noise_std: float = 0.0):
        self.noise_std = _nonneg("IdealSensor", "noise_std", noise_std)

    def sample_block(self, dt: float, model: MultibodyModel, p=None) -> SampleBlock:
        """Return the sensor block.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0; the ideal sensor does not depend on it).
        model : MultibodyModel
            The plant model whose output ``h`` is measured.
        p : array_like, optional
            True model parameters used in ``h`` (default ``model.p_default``).

        Returns
        -------
        SampleBlock
            No state; ``w`` = standard normal numbers (``n_out``); ``p = [model p;
            noise_std]``; no log.
        """
        _positive_dt(dt)
        if not isinstance(model, MultibodyModel):
            raise BenchError(
                f"IdealSensor: model must be a MultibodyModel, got {type(model).__name__}"
            )
        pm = _model_p(model, p)
        n, ny, npm = model.n, model.n_out, pm.size
        h = model.functions["h"]

        def build() -> ca.Function:
            def body(t, x, inp, w, p):
                y = h(inp[:n], inp[n : 2 * n], p[:npm]) + p[npm] * w
                return ca.SX(0, 1), y, ca.SX(0, 1)

            return make_block(
                "sensor", n_x=0, n_in=2 * n, n_w=ny, n_p=npm + 1, body=body,
                exogenous=_normal(ny),
            ).fn  # fmt: skip

        fn = cached_function(("ideal_sensor", h.serialize(), n, ny, npm), build)
        return SampleBlock(
            name="sensor",
            fn=fn,
            x0=np.zeros(0),
            p=np.concatenate([pm, [self.noise_std]]),
            exogenous=_normal(ny, self.noise_std),
            exogenous_into=_normal_into(ny, self.noise_std),
        )

    def __repr__(self) -> str:
        return f"IdealSensor(noise_std={self.noise_std:g})"


class EncoderVelocitySensor:
    """Velocity from an incremental encoder: quantise, difference, filter, add noise.

    Parameters
    ----------
    coordinate : int or str
        Index or name of the measured coordinate; the model's (single) output must be
        this coordinate's velocity. Default 0 (``phi1`` of the torsional oscillator).
    counts_per_rev : float
        Encoder counts per revolution (> 0; after quadrature decoding). Default 10000: a
        2500-line incremental optical encoder with 4x quadrature decoding, a common
        industrial servo-motor encoder. One count is 6.3e-4 rad, i.e. a velocity
        resolution of 0.63 rad/s at 1 kHz and 1.26 rad/s at 2 kHz before filtering.
    filter : LowPassFilter, optional
        Velocity filter. Default ``LowPassFilter("first_order", 100.0)`` (see there).
    noise_std : float
        Additive white Gaussian velocity noise (rad/s, >= 0). Default 0: the encoder is
        digital, its error is the quantisation modelled above.

    Raises
    ------
    BenchError
        On a non-positive resolution, negative noise, or (when the block is built) a model
        whose output is not the velocity of ``coordinate``.
    """

    def __init__(
        self,
        coordinate: int | str = 0,
        counts_per_rev: float = 10000.0,
        filter: LowPassFilter | None = None,
        noise_std: float = 0.0,
    ):
        if isinstance(coordinate, bool) or not isinstance(coordinate, int | str | np.integer):
            raise BenchError(
                f"EncoderVelocitySensor.coordinate must be an index or a name, got {coordinate!r}"
            )
        self.coordinate = coordinate
        cpr = float(counts_per_rev)
        if not np.isfinite(cpr) or cpr <= 0:
            raise BenchError(
                f"EncoderVelocitySensor.counts_per_rev must be finite and > 0, got {counts_per_rev}"
            )
        self.counts_per_rev = cpr
        self.filter = LowPassFilter() if filter is None else filter
        if not isinstance(self.filter, LowPassFilter):
            raise BenchError(
                f"EncoderVelocitySensor.filter must be a LowPassFilter, "
                f"got {type(self.filter).__name__}"
            )
        self.noise_std = _nonneg("EncoderVelocitySensor", "noise_std", noise_std)

    def resolve(self, model: MultibodyModel) -> int:
        """Return the coordinate index, checking that the model's output is its velocity.

        Parameters
        ----------
        model : MultibodyModel
            The plant model; it must have one output, and ``h(q, v, p_default)`` must
            equal ``v[coordinate]`` (checked at three random states). :attr:`coordinate`
            is looked up in ``model.coordinate_names`` if it is a name, or checked
            against ``0 .. model.n - 1`` if it is an index.

        Raises
        ------
        BenchError
            If the coordinate is unknown or ``h(q, v) != v[coordinate]`` for the model.
        """
        key = (
            model.functions["h"].serialize(),
            model.p_default.tobytes(),
            tuple(model.coordinate_names),
            self.coordinate,
        )
        known = _RESOLVED.get(key)
        if known is not None:
            return known
        c = self._resolve(model)
        if len(_RESOLVED) >= 256:
            _RESOLVED.pop(next(iter(_RESOLVED)))
        _RESOLVED[key] = c
        return c

    def _resolve(self, model: MultibodyModel) -> int:
        n = model.n
        c = self.coordinate
        if isinstance(c, str):
            if c not in model.coordinate_names:
                raise BenchError(
                    f"EncoderVelocitySensor.coordinate {c!r} is not a coordinate of the model; "
                    f"known: {list(model.coordinate_names)}"
                )
            c = model.coordinate_names.index(c)
        c = int(c)
        if not 0 <= c < n:
            raise BenchError(f"EncoderVelocitySensor.coordinate must be in 0..{n - 1}, got {c}")
        if model.n_out != 1:
            raise BenchError(
                f"EncoderVelocitySensor measures one velocity; the model has {model.n_out} outputs"
            )
        rng = np.random.default_rng(0)
        hf = model.functions["h"]
        for _ in range(3):
            q, v = rng.standard_normal(n), rng.standard_normal(n)
            if abs(float(hf(q, v, model.p_default)) - v[c]) > 1e-12 * (1 + abs(v[c])):
                raise BenchError(
                    f"EncoderVelocitySensor: the model output is not the velocity of coordinate "
                    f"{model.coordinate_names[c]!r}; use IdealSensor or another coordinate"
                )
        return c

    def x0(self) -> np.ndarray:
        """Initial state ``[started (0), previous count, filter states]`` (all zero)."""
        return np.zeros(2 + self.filter.n_state)

    def sample_block(self, dt: float, model: MultibodyModel, p=None) -> SampleBlock:
        """Return the sensor block.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0); the filter cutoff must lie below ``1/(2 dt)``.
        model : MultibodyModel
            The plant model (its output must be the velocity of ``coordinate``).
        p : array_like, optional
            True model parameters (accepted for a uniform interface; the encoder chain
            does not use them).

        Returns
        -------
        SampleBlock
            State ``[started, previous count, filter states]``; ``w`` = one standard
            normal number per sample; ``p = [counts_per_rev, cutoff_hz, noise_std, dt,
            filter coefficients]`` (:meth:`LowPassFilter.coefficients`, computed once per
            run instead of every sample); the sampling period is a number: one function
            serves every rate, the coordinate and the filter kind are its structure; log
            = raw velocity (``v_raw``).
        """
        dt = _positive_dt(dt)
        if not isinstance(model, MultibodyModel):
            raise BenchError(
                f"EncoderVelocitySensor: model must be a MultibodyModel, got {type(model).__name__}"
            )
        _model_p(model, p)
        self.filter.check(dt)
        c = self.resolve(model)
        filt = self.filter
        coef = filt.coefficients(dt)
        n_coef = coef.size

        def build() -> ca.Function:
            def body(t, x, inp, w, p):
                cpr, sd, dts = p[0], p[2], p[3]
                started, prev = x[0], x[1]
                z = x[2:]
                count = ca.floor(inp[c] * cpr / (2.0 * math.pi))
                raw = ca.if_else(
                    started > 0.5, (count - prev) * (2.0 * math.pi) / (cpr * dts), 0.0
                )
                z_next, y = filt.step(z, raw, [p[4 + i] for i in range(n_coef)])
                y = y + sd * w[0]
                return ca.vertcat(1.0, count, z_next), y, raw

            return make_block(
                "sensor", n_x=self.x0().size, n_in=2 * model.n, n_w=1, n_p=4 + n_coef, body=body,
                log_names=tuple(expand_names("v_raw", 1)), exogenous=_normal(1),
            ).fn  # fmt: skip

        fn = cached_function(("encoder_sensor", c, model.n, filt.kind), build)
        return SampleBlock(
            name="sensor",
            fn=fn,
            x0=self.x0(),
            p=np.array([self.counts_per_rev, filt.cutoff_hz, self.noise_std, dt, *coef]),
            log_names=tuple(expand_names("v_raw", 1)),
            exogenous=_normal(1, self.noise_std),
            exogenous_into=_normal_into(1, self.noise_std),
        )

    def __repr__(self) -> str:
        return (
            f"EncoderVelocitySensor(coordinate={self.coordinate!r}, "
            f"counts_per_rev={self.counts_per_rev:g}, "
            f"filter={self.filter!r}, noise_std={self.noise_std:g})"
        )
