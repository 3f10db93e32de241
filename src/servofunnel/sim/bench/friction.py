"""Dry friction on one generalised coordinate: Coulomb level, breakaway level, Stribeck.

A :class:`CoulombFriction` element describes the friction law acting on one coordinate
``q_i`` of a plant. The plant (:class:`~servofunnel.sim.bench.plant.Plant`) integrates it with
an event-resolving stick-slip scheme (see the :mod:`~servofunnel.sim.bench.plant` module
docstring): while the coordinate sticks (``v_i`` exactly zero) friction is the
constraint force that keeps it stuck, bounded by the breakaway level ``Fs``; while it
slips in direction ``s = +-1`` the force is

.. math::

    F_i = -s \\left(F_c + (F_s - F_c)\\, e^{-(v_i / v_s)^2}\\right) - c_v\\, v_i

(Coulomb level ``F_c``, static/breakaway level ``F_s >= F_c``, Stribeck velocity ``v_s``,
viscous coefficient ``c_v``). The slip direction ``s`` is held over each integration
substep, so the force is smooth inside the Runge-Kutta stages; a zero crossing of ``v_i``
ends the substep in the stuck state (see the plant).

All four numbers are passed to the compiled plant kernel as parameters (the plant block's
``p``), so a sweep over friction levels reuses one kernel; only the coordinate index is
structural.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from servofunnel.sim.bench.integrators import BenchError

__all__ = ["CoulombFriction"]


def _check(name: str, value: float, *, low: float, strict: bool, unit: str) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise BenchError(f"CoulombFriction.{name} must be a number, got {value!r}") from None
    ok = np.isfinite(value) and (value > low if strict else value >= low)
    if not ok:
        rel = ">" if strict else ">="
        raise BenchError(
            f"CoulombFriction.{name} must be finite and {rel} {low:g} {unit}, got {value}"
        )
    return value


@dataclass(frozen=True)
class CoulombFriction:
    """Coulomb friction with breakaway (static) level and Stribeck decay on one coordinate.

    Parameters
    ----------
    coordinate : int or str
        Index (``0 .. n-1``) or name (``model.coordinate_names``) of the coordinate the
        friction acts on. Resolved by the plant.
    Fc : float
        Coulomb (kinetic) friction level, >= 0, in the coordinate's force unit (N m for
        a rotation). No default: the level is a property of the bench (see
        :func:`~servofunnel.sim.bench.presets.torsional_bench` for the documented value).
    Fs : float, optional
        Static (breakaway) level, >= ``Fc``: the largest constraint force the contact
        transmits while stuck, and the friction level at zero slip velocity. Default
        ``Fc`` (pure Coulomb friction, the model the paper uses: without breakaway data
        assuming a higher static level would invent a Stribeck effect).
    vs : float
        Stribeck velocity (> 0, rad/s or m/s): the slip speed over which the friction
        level decays from ``Fs`` to ``Fc``. Default 0.01 rad/s: the Stribeck velocities
        reported for lubricated rolling and sliding bearings lie between about 1e-3 and
        1e-1 (rad/s or m/s); 1e-2 is the geometric middle. Irrelevant when ``Fs == Fc``.
    viscous : float
        Viscous coefficient ``c_v >= 0`` of the contact (N m s/rad), acting only while
        slipping (at ``v = 0`` it vanishes anyway). Default 0: a viscous contribution
        of the bearing is not identified, and the bench's relative damping ``d`` is
        already part of the model.

    Raises
    ------
    BenchError
        If a level is negative or not finite, ``Fs < Fc``, ``vs <= 0`` or
        ``viscous < 0``.
    """

    coordinate: int | str
    Fc: float
    Fs: float | None = None
    vs: float = 0.01
    viscous: float = 0.0

    def __post_init__(self):
        if isinstance(self.coordinate, bool) or not isinstance(
            self.coordinate, int | str | np.integer
        ):
            raise BenchError(
                f"CoulombFriction.coordinate must be an index or a coordinate name, "
                f"got {self.coordinate!r}"
            )
        if isinstance(self.coordinate, np.integer):
            object.__setattr__(self, "coordinate", int(self.coordinate))
        Fc = _check("Fc", self.Fc, low=0.0, strict=False, unit="(force unit)")
        Fs = (
            Fc
            if self.Fs is None
            else _check("Fs", self.Fs, low=0.0, strict=False, unit="(force unit)")
        )
        if Fs < Fc:
            raise BenchError(f"CoulombFriction.Fs must be >= Fc = {Fc} (breakaway level), got {Fs}")
        vs = _check("vs", self.vs, low=0.0, strict=True, unit="(velocity unit)")
        visc = _check("viscous", self.viscous, low=0.0, strict=False, unit="(force per velocity)")
        object.__setattr__(self, "Fc", Fc)
        object.__setattr__(self, "Fs", Fs)
        object.__setattr__(self, "vs", vs)
        object.__setattr__(self, "viscous", visc)

    #: names of the parameter entries, in the order of :meth:`params`
    param_names = ("Fc", "Fs", "vs", "viscous")

    def params(self) -> np.ndarray:
        """Return the numeric parameters ``[Fc, Fs, vs, viscous]``."""
        return np.array([self.Fc, self.Fs, self.vs, self.viscous], dtype=float)

    def resolve(self, coordinate_names: tuple[str, ...]) -> int:
        """Return the coordinate index for a model with these coordinate names.

        Parameters
        ----------
        coordinate_names : tuple of str
            The model's coordinate names (``MultibodyModel.coordinate_names``), in
            order; :attr:`coordinate` is looked up among them if it is a name, or
            checked against ``0 .. len(coordinate_names) - 1`` if it is an index.

        Raises
        ------
        BenchError
            If the index is out of range or the name unknown.
        """
        n = len(coordinate_names)
        c = self.coordinate
        if isinstance(c, str):
            if c not in coordinate_names:
                raise BenchError(
                    f"CoulombFriction.coordinate {c!r} is not a coordinate of the model; "
                    f"known: {list(coordinate_names)}"
                )
            return coordinate_names.index(c)
        if not 0 <= c < n:
            raise BenchError(f"CoulombFriction.coordinate must be in 0..{n - 1}, got {c}")
        return c

    @staticmethod
    def slip_force(v, s, pf, stribeck: bool = True):
        """Friction force while slipping in direction ``s`` (held), symbolic or numeric.

        Parameters
        ----------
        v : casadi.SX or float
            Slip velocity of the coordinate.
        s : casadi.SX or float
            Slip direction ``+1`` or ``-1`` (held over the substep).
        pf : casadi.SX or sequence
            The parameters ``[Fc, Fs, vs, viscous]``.
        stribeck : bool
            Include the Stribeck term. A structural choice made when the plant is built
            (``Fs != Fc``): without it the compiled substep has no ``exp`` per stage, and
            ``Fs`` still sets the breakaway level.

        Returns
        -------
        The force ``-s (Fc + (Fs - Fc) exp(-(v/vs)^2)) - viscous v``.
        """
        Fc, Fs, vs, visc = pf[0], pf[1], pf[2], pf[3]
        if not stribeck:
            return -s * Fc - visc * v
        # the argument is capped at 50 (exp(-50) = 2e-22): exp of a large negative argument
        # takes glibc's slow underflow path, which dominated the compiled plant's cost
        return -s * (Fc + (Fs - Fc) * ca.exp(-ca.fmin((v / vs) ** 2, 50.0))) - visc * v
