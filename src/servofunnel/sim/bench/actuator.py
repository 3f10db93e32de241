"""The actuator of the simulated bench: delay, saturation, gain, first- or second-order lag.

:class:`Actuator` turns the controller's input ``u_k`` (the bench's input unit: a current
or voltage command, not a torque) into the torque the plant feels on each integration
substep of ``[t_k, t_k + dt)``, in this order (see ``docs/architecture.md``, *apply*):

1. **delay** of ``d`` whole samples: the command acting over ``[t_k, t_k + dt)`` is
   ``u_{k-d}``; before the first command arrives it is 0;
2. **saturation** of the command to ``[-saturation, +saturation]`` (input units: the
   command range of the amplifier interface);
3. **gain**: torque command ``tau_c = gain * u`` (N m per input unit; the motor constant
   times the amplifier's transconductance);
4. optional first-order **lag** ``T tau' = tau_c - tau`` (the current loop's closed-loop
   bandwidth), integrated exactly over each substep for the held command
   ``tau_c``: ``tau(t0 + s) = tau_c + (tau(t0) - tau_c) exp(-s/T)``. The torque the
   plant receives for a substep of length ``h`` is the exact mean over that substep,
   ``tau_c + (tau(t0) - tau_c) (T/h) (1 - exp(-h/T))``, so the impulse delivered to the
   plant is exact (the plant holds it constant over the substep).

Block layout (:meth:`Actuator.sample_block`): ``inp = u_k`` (``m`` entries); state
``x = [u_{k-1}, ..., u_{k-d}  (d*m, newest first); tau (m, lag state, only with a lag)]``;
(with a second-order current loop: ``tau (m), tau' (m)``); ``out`` = torque for each
substep, ``n_sub * m`` entries substep-major; ``log`` = the mean torque applied over the
period (``tau`` or ``tau[i]``); ``p = [gain (m), saturation (m), T, dt, coefficients]``
(``T`` only with a lag; ``w, zeta`` instead with a current loop; the lag's coefficients
for the substep, see :meth:`Actuator.block_parameters`), so gain, limits, time constants
and the sampling period vary without recompiling. Structural (a new function): the delay ``d``
(the state size), lag or current loop or neither, the substep count and ``m``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import casadi as ca
import numpy as np

from servofunnel.core.blocks import SampleBlock, cached_function, make_block
from servofunnel.core.protocols import expand_names
from servofunnel.sim.bench.integrators import BenchError
from servofunnel.sim.bench.plant import _positive_dt, _substeps

__all__ = ["Actuator"]


def _vector(name: str, value, m: int) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float)).reshape(-1)
    if arr.size == 1:
        arr = np.full(m, arr[0])
    if arr.size != m:
        raise BenchError(
            f"Actuator.{name} must be a scalar or have m = {m} entries, got {arr.size}"
        )
    return arr


class Actuator:
    """Delay, saturation, gain and optional first-order lag between controller and plant.

    Parameters
    ----------
    gain : float or sequence of float
        Torque per input unit (N m per unit), finite and non-zero; one value or one per
        input. Default 12.5 N m per unit: the hypothesis ``1 / f_act`` of the paper's best
        feedforward tuning ``P_ffw5`` (``f_act = 0.08``, an assumption), i.e. the value
        for which that tuning is an exact motor-constant compensation. It is an inference,
        not a measured constant.
    saturation : float or sequence of float or None
        Limit of the command in input units (> 0), applied before the gain; ``None`` for
        no limit. Default 10 units: the +-10 V analog command interface of standard servo
        amplifiers (with the default gain +-125 N m, the peak torque class of a mid-size
        direct-drive torque motor).
    lag : float or None
        Time constant of the first-order torque lag in s (> 0), or ``None`` for an ideal
        torque source. Default ``None``: the torque follows the command within the
        substep (a current loop much faster than the sampling period).
    delay : int
        Transport delay in whole samples (>= 0). Default 0; a sampled controller that
        writes its output at the start of the next period has delay 1 (see the preset).
    current_loop : tuple of float or None
        ``(f_n, zeta)``: natural frequency in Hz (> 0) and damping ratio (``0 < zeta < 1``)
        of a second-order current loop, instead of ``lag``. Default ``None``.

    Raises
    ------
    BenchError
        On a zero or non-finite gain, a non-positive saturation or lag, or a negative or
        non-integer delay, a current loop out of range or given together with a lag.
    """

    def __init__(
        self,
        gain: float | Sequence[float] = 12.5,
        saturation: float | Sequence[float] | None = 10.0,
        lag: float | None = None,
        delay: int = 0,
        current_loop: tuple[float, float] | None = None,
    ):
        g = np.atleast_1d(np.asarray(gain, dtype=float)).reshape(-1)
        if g.size == 0 or not np.all(np.isfinite(g)) or np.any(g == 0):
            raise BenchError(
                f"Actuator.gain must be finite and non-zero (N m per unit), got {gain!r}"
            )
        self.gain = g if g.size > 1 else float(g[0])
        if saturation is None:
            self.saturation = None
        else:
            sat = np.atleast_1d(np.asarray(saturation, dtype=float)).reshape(-1)
            if sat.size == 0 or np.any(np.isnan(sat)) or np.any(sat <= 0):
                raise BenchError(
                    f"Actuator.saturation must be > 0 (input units) or None, got {saturation!r}"
                )
            self.saturation = sat if sat.size > 1 else float(sat[0])
        if lag is not None:
            lag = float(lag)
            if not np.isfinite(lag) or lag <= 0:
                raise BenchError(f"Actuator.lag must be a time constant > 0 s or None, got {lag}")
        self.lag = lag
        if isinstance(delay, bool) or int(delay) != delay or delay < 0:
            raise BenchError(f"Actuator.delay must be an integer >= 0 (samples), got {delay!r}")
        self.delay = int(delay)
        if current_loop is not None:
            if lag is not None:
                raise BenchError("Actuator: give either lag or current_loop, not both")
            try:
                fn, zeta = (float(v) for v in current_loop)
            except (TypeError, ValueError):
                raise BenchError(
                    f"Actuator.current_loop must be (f_n in Hz, zeta), got {current_loop!r}"
                ) from None
            if not np.isfinite(fn) or fn <= 0:
                raise BenchError(f"Actuator.current_loop: f_n must be > 0 Hz, got {fn}")
            if not 0 < zeta < 1:
                raise BenchError(f"Actuator.current_loop: zeta must be in (0, 1), got {zeta}")
            current_loop = (fn, zeta)
        self.current_loop = current_loop

    @property
    def _n_lag(self) -> int:
        """Lag states per input: 0 (none), 1 (first order), 2 (current loop)."""
        return 2 if self.current_loop is not None else (1 if self.lag is not None else 0)

    def params(self, m: int) -> np.ndarray:
        """Return the block parameters ``[gain (m), saturation (m), T]`` for ``m`` inputs.

        ``T`` (the lag time constant in s) is present only when :attr:`lag` is set; with
        :attr:`current_loop` ``w = 2 pi f_n`` (rad/s) and ``zeta`` take its place; a
        missing saturation is encoded as ``inf``.

        Parameters
        ----------
        m : int
            Number of inputs, ``>= 1``; scalar gain and saturation are broadcast to it.

        Raises
        ------
        BenchError
            If a vector gain or saturation does not have ``m`` entries.
        """
        g = _vector("gain", self.gain, m)
        sat = (
            np.full(m, np.inf)
            if self.saturation is None
            else _vector("saturation", self.saturation, m)
        )
        parts = [g, sat] + ([np.array([self.lag])] if self.lag is not None else [])
        if self.current_loop is not None:
            fn, zeta = self.current_loop
            parts.append(np.array([2.0 * np.pi * fn, zeta]))
        return np.concatenate(parts)

    def x0(self, m: int) -> np.ndarray:
        """Return the initial state: empty delay line (zeros) and zero torque.

        Parameters
        ----------
        m : int
            Number of inputs, ``>= 1``; the state has ``delay * m`` delay-line entries
            plus ``m`` lagged torques when :attr:`lag` is set (``2 m``, torque and its rate,
            with :attr:`current_loop`).
        """
        return np.zeros(self.delay * m + self._n_lag * m)

    def sample_block(self, dt: float, n_sub: int, m: int) -> SampleBlock:
        """Return the actuator's update over one sampling period.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0).
        n_sub : int
            Plant substeps per period (>= 1): the number of torque values produced.
        m : int
            Number of inputs (>= 1).

        Returns
        -------
        SampleBlock
            ``fn(t, x, u_k, w, p) -> (x_next, torques (n_sub*m), mean torque (m))``.
        """
        dt = _positive_dt(dt)
        n_sub = _substeps(n_sub, "n_sub")
        m = _substeps(m, "m")
        pv = self.block_parameters(dt, n_sub, m)
        key = ("actuator", self.delay, self._n_lag, n_sub, m)
        fn = cached_function(key, lambda: self._function(n_sub, m, pv.size))
        return SampleBlock(
            name="actuator",
            fn=fn,
            x0=self.x0(m),
            p=pv,
            log_names=tuple(expand_names("tau", m)),
        )

    def block_parameters(self, dt: float, n_sub: int, m: int) -> np.ndarray:
        """The block's parameter vector for sampling period ``dt``.

        The lag's coefficients for the substep ``h = dt / n_sub`` are computed here, once
        per run, in the operations (and library functions) the compiled code used to
        repeat every sample, so the results are the same to the bit.

        Parameters
        ----------
        dt : float
            Sampling period in s (> 0).
        n_sub : int
            Plant substeps per period (>= 1).
        m : int
            Number of inputs (>= 1).

        Returns
        -------
        numpy.ndarray
            :meth:`params`, then ``dt``, then with a lag ``exp(-h/T), (T/h)(1 - exp(-h/T))``;
            with a current loop the entries of ``exp(A h)`` (``e00, e01, e10, e11``) and
            ``-2 zeta / w``, ``w^2``.
        """
        dt = _positive_dt(dt)
        h = dt / _substeps(n_sub, "n_sub")
        pv = self.params(m)
        extra: list[float] = []
        if self.current_loop is not None:
            w, zeta = float(pv[2 * m]), float(pv[2 * m + 1])
            sigma, wd = zeta * w, w * math.sqrt(1.0 - zeta * zeta)
            ex = math.exp(-sigma * h)
            c, s_ = math.cos(wd * h), math.sin(wd * h) / wd
            extra = [ex * (c + sigma * s_), ex * s_, ex * (-w * w * s_), ex * (c - sigma * s_),
                     -2.0 * zeta / w, w * w]  # fmt: skip
        elif self.lag is not None:
            T = float(pv[2 * m])
            a = math.exp(-h / T)
            extra = [a, T / h * (1.0 - a)]
        return np.concatenate([pv, [dt], extra])

    def _function(self, n_sub: int, m: int, n_p: int) -> ca.Function:
        """The update of one period for this structure; ``dt`` is the last entry of ``p``."""
        d = self.delay
        has_lag = self._n_lag > 0
        second = self.current_loop is not None

        def _second_order(buf_next, tau_c, z, pc, h):
            # pc = [e00, e01, e10, e11, -2 zeta / w, w^2]: exp(A h) with
            # A = [[0, 1], [-w^2, -2 zeta w]], and the first row of A^{-1}
            e00, e01, e10, e11, k0, w2 = (pc[i] for i in range(6))
            tau, rate = z[:m], z[m:]
            outs = []
            for _ in range(n_sub):
                a0, a1 = tau - tau_c, rate
                # first row of A^{-1} (exp(A h) - I) z0, A^{-1} = [[-2 zeta / w, -1 / w^2], [1, 0]]
                m0 = (e00 - 1.0) * a0 + e01 * a1
                m1 = e10 * a0 + (e11 - 1.0) * a1
                outs.append(tau_c + (k0 * m0 - m1 / w2) / h)
                tau, rate = tau_c + e00 * a0 + e01 * a1, e10 * a0 + e11 * a1
            total = outs[0]
            for o in outs[1:]:
                total = total + o
            return ca.vertcat(buf_next, tau, rate), ca.vertcat(*outs), total / n_sub

        i_dt = 2 * m + (2 if second else 1 if has_lag else 0)  # dt, then the coefficients

        def body(t, x, inp, w, p):
            gain, sat = p[:m], p[m : 2 * m]
            h = p[i_dt] / n_sub
            buf = x[: d * m]
            u = buf[(d - 1) * m : d * m] if d else inp
            u = ca.fmin(ca.fmax(u, -sat), sat)
            tau_c = gain * u
            # (explicit d > 1 test: slicing a 1x1 SX with [:0] gives a 1x0, not a 0x1)
            buf_next = (ca.vertcat(inp, buf[: (d - 1) * m]) if d > 1 else inp) if d else ca.SX(0, 1)
            if not has_lag:
                out = ca.repmat(tau_c, n_sub, 1)
                return ca.vertcat(buf_next), out, tau_c
            if second:
                z = x[d * m : d * m + 2 * m]
                return _second_order(buf_next, tau_c, z, p[i_dt + 1 : i_dt + 7], h)
            a, mean_factor = p[i_dt + 1], p[i_dt + 2]
            tau = x[d * m : d * m + m]
            outs = []
            for _ in range(n_sub):
                outs.append(tau_c + (tau - tau_c) * mean_factor)
                tau = tau_c + (tau - tau_c) * a
            total = outs[0]
            for o in outs[1:]:
                total = total + o
            return ca.vertcat(buf_next, tau), ca.vertcat(*outs), total / n_sub

        return make_block(
            "actuator",
            n_x=self.x0(m).size,
            n_in=m,
            n_w=0,
            n_p=n_p,
            body=body,
            log_names=tuple(expand_names("tau", m)),
        ).fn

    def __repr__(self) -> str:
        return (
            f"Actuator(gain={self.gain!r}, saturation={self.saturation!r}, lag={self.lag!r}, "
            f"delay={self.delay}, current_loop={self.current_loop!r})"
        )
