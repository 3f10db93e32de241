"""The sampled twin as a smooth CasADi map, for gradient-based fitting.

:class:`TwinModel` reproduces the bench's sampling semantics (``docs/architecture.md``):
at ``t_k`` the sensor reads the state, the command applied over ``[t_k, t_{k+1})`` is
``u_{k-d}`` (the delay is applied to the input sequence before the map), saturated,
scaled by the gain and passed through the first-order lag with the exact mean over each
substep; the plant is integrated with the bench's Runge-Kutta method and substeps.
The measurement of the encoder chain is the filtered backward difference of ``phi1``
(the encoder's quantisation is not modelled: it is the measurement noise); the ideal
sensor measures ``phi1'``.

One thing differs from the exact twin, on purpose: the friction force is smoothed,
``-(Fc + (Fs - Fc) exp(-(v/vs)^2)) tanh(v / eps) - viscous v``, so the map is
differentiable. The fit's result is then verified with the exact, non-smooth twin
(:func:`servofunnel.ident.data.replay`).

State ``x = [phi1 - phi2, phi1', phi2', tau (lag, if any), filter states, y]``; the map
``F(x_k, u_k, theta) -> (x_{k+1}, y_k)`` with ``theta`` the physical values in the order of
:data:`THETA`.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca

from servofunnel.sim.bench.integrators import butcher_table
from servofunnel.sim.bench.sensors import LowPassFilter

__all__ = ["THETA", "TwinModel"]

#: the physical values of the map's parameter vector, in order (``[bench]`` keys)
THETA: tuple[str, ...] = ("I1", "I2", "k", "d", "gain", "Fc", "Fs", "vs", "viscous", "lag")


class TwinModel:
    """The smooth sampled twin of a torsional bench.

    Parameters
    ----------
    bench : dict
        ``[bench]`` values (``torsional_bench`` keywords): structure (``sensor``,
        ``filter``, ``cutoff_hz``, ``method``, ``substeps``, ``saturation``) and whether
        there is a lag (``lag`` > 0, or ``lag_state``).
    dt : float
        Sampling period in s.
    smoothing : float
        ``eps`` of the friction's ``tanh(v / eps)`` in rad/s (> 0).
    lag_state : bool
        Model the first-order lag (needed when ``actuator.lag`` is fitted).
    substeps : int, optional
        Runge-Kutta substeps per sample (default: the bench's). The smooth map needs no
        substeps to resolve friction stops, only for accuracy.
    """

    def __init__(
        self,
        bench: dict[str, Any],
        dt: float,
        *,
        smoothing: float,
        lag_state: bool,
        substeps: int | None = None,
    ):
        self.dt = float(dt)
        self.eps = float(smoothing)
        self.has_lag = bool(lag_state)
        self.sensor = bench["sensor"]
        self.filter = LowPassFilter(bench["filter"], bench["cutoff_hz"])
        if self.sensor == "encoder":
            self.filter.check(self.dt)
        self.cutoff = float(bench["cutoff_hz"])
        sat = bench.get("saturation")
        self.saturation = math.inf if sat is None else float(sat)
        self.table = butcher_table(bench["method"])
        self.substeps = int(bench["substeps"] if substeps is None else substeps)
        self.stribeck = bench.get("Fs") is not None and bench["Fs"] != bench["Fc"]
        nz = self.filter.n_state if self.sensor == "encoder" else 0
        self.n_x = 3 + (1 if self.has_lag else 0) + nz + (1 if self.sensor == "encoder" else 0)
        self.n_z = nz
        self.F = self._sample_map()

    def _sample_map(self) -> ca.Function:
        x = ca.SX.sym("x", self.n_x)
        u = ca.SX.sym("u")
        th = ca.SX.sym("theta", len(THETA))
        I1, I2, k, d, gain, Fc, Fs, vs, visc, T = (th[i] for i in range(len(THETA)))
        tw, v1, v2 = x[0], x[1], x[2]
        i = 3
        tau = None
        if self.has_lag:
            tau = x[i]
            i += 1
        z = x[i : i + self.n_z]
        i += self.n_z
        y_k = x[i] if self.sensor == "encoder" else v1
        h = self.dt / self.substeps
        us = ca.fmin(ca.fmax(u, -self.saturation), self.saturation)
        tau_c = gain * us
        eps = self.eps
        stribeck = self.stribeck

        def rhs(_t, s, torque):
            a_tw, a_v1, a_v2 = s[0], s[1], s[2]
            shaft = k * a_tw + d * (a_v1 - a_v2)
            level = Fc + (Fs - Fc) * ca.exp(-((a_v1 / vs) ** 2)) if stribeck else Fc
            fr = -level * ca.tanh(a_v1 / eps) - visc * a_v1
            return ca.vertcat(a_v1 - a_v2, (torque - shaft + fr) / I1, shaft / I2, a_v1)

        s = ca.vertcat(tw, v1, v2, 0.0)  # last entry: integral of phi1' over the period
        for _ in range(self.substeps):
            if self.has_lag:
                a = ca.exp(-h / T)
                torque = tau_c + (tau - tau_c) * (T / h) * (1.0 - a)
                tau = tau_c + (tau - tau_c) * a
            else:
                torque = tau_c
            s = self.table.step(lambda t_, y_, tq=torque: rhs(t_, y_, tq), 0.0, s, h)
        parts = [s[0], s[1], s[2]]
        if self.has_lag:
            parts.append(tau)
        if self.sensor == "encoder":
            r = s[3] / self.dt
            z_next, y_next = self.filter.apply(z, r, self.cutoff, self.dt)
            parts += [z_next, y_next]
        return ca.Function("twin_sample", [x, u, th], [ca.vertcat(*parts), y_k])

    def interval(self, length: int) -> ca.Function:
        """``Phi(x0, U (length,), theta) -> (x_end, Y (length,))``: ``length`` samples.

        Parameters
        ----------
        length : int
            Number of samples of the interval (>= 1).

        Returns
        -------
        casadi.Function
            The map from the initial state, the inputs and ``theta`` (``THETA`` order) to
            the final state and the outputs.
        """
        acc = self.F.mapaccum("twin_acc", int(length), [0], [0])
        x0 = ca.MX.sym("x0", self.n_x)
        U = ca.MX.sym("U", 1, int(length))
        th = ca.MX.sym("theta", len(THETA))
        X, Y = acc(x0, U, th)
        return ca.Function("twin_interval", [x0, U, th], [X[:, -1], Y.T])

    def velocity_index(self) -> int:
        """Index of ``phi1'`` in the state."""
        return 1
