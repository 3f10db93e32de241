"""The two-degree-of-freedom controller: feedforward plus funnel feedback.

.. math::

    u_k = f_{act}\\, u_{ffw,k} + f_{fric} + u_{fb,k}

``u_ffw`` comes from the servo-constraint inverse model of the nominal plant
(:class:`~servofunnel.core.feedforward.ServoConstraintFeedforward`, solved online one step per
sample, or read from a precomputed :class:`~servofunnel.core.feedforward.FeedforwardTable`);
``u_fb`` from a feedback controller such as
:class:`~servofunnel.core.feedback.FunnelController`. Either part may be omitted.

The tuning factors are the paper's (SPEC §3): ``f_act`` scales the nominal torque to the
actuator's input unit, ``f_fric`` is a constant offset compensating Coulomb friction.
The paper writes ``f_fric`` as a constant, and so does this class by default
(``friction_mode="constant"``); physically it compensates friction *in the direction of
motion*, which ``friction_mode="reference"`` implements as
``f_fric * sign(y_ref(t))`` for a velocity output such as the paper's ``y = phi1'``
(the reference *is* the commanded velocity of the frictional coordinate; zero while it
is zero). Both tuning factors
belong to the feedforward branch and are ignored when there is none.

All signals are logged under fixed names (``LOG_NAMES``); a part that is absent logs
zeros (``psi`` logs NaN without a funnel), so results of every controller share one
schema.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from servofunnel.core.blocks import SampleBlock, make_block
from servofunnel.core.feedforward.table import feedforward_on_grid
from servofunnel.core.protocols import Controller, expand_names

__all__ = ["LOG_FIELDS", "TwoDOFController"]

#: Logged signals of the two-degree-of-freedom controller, in order; vector-valued ones
#: (length m) are expanded with :func:`~servofunnel.core.protocols.expand_names`.
LOG_FIELDS: tuple[tuple[str, bool], ...] = (
    ("y_ref", True),
    ("e", True),
    ("psi", False),
    ("gain", False),
    ("outside", False),
    ("u_ffw", True),
    ("u_fb", True),
    ("u", True),
    ("newton_iters", False),
)


def _log_names(m: int) -> tuple[str, ...]:
    names: list[str] = []
    for base, vec in LOG_FIELDS:
        names += expand_names(base, m) if vec else [base]
    return tuple(names)


class TwoDOFController(Controller):
    """``u = f_act * u_ffw + f_fric + u_fb`` with either part optional.

    Parameters
    ----------
    feedforward : ServoConstraintFeedforward or FeedforwardTable, optional
        Online solver (``step`` solves one Newton step) or lookup table.
    feedback : Controller, optional
        Feedback controller with a ``reference`` attribute (e.g. ``FunnelController``).
    f_act : float
        Actuator scale applied to ``u_ffw`` (SPEC §3, P_ffw sets). Default 1.
    f_fric : float
        Friction offset added when a feedforward is present. Default 0.
    friction_mode : {"constant", "reference"}
        ``"constant"``: ``f_fric`` added as is (the paper); ``"reference"``:
        ``f_fric * sign(y_ref)``, the commanded direction of motion when the output is
        the velocity of the frictional coordinate.
    reference : Reference, optional
        The reference for the logged error when it cannot be taken from the parts.

    Raises
    ------
    ValueError
        If neither part is given, the parts disagree on ``m``, or a factor is not finite.
    """

    def __init__(
        self,
        feedforward: Any | None = None,
        feedback: Controller | None = None,
        *,
        f_act: float = 1.0,
        f_fric: float = 0.0,
        friction_mode: str = "constant",
        reference: Any | None = None,
    ):
        if feedforward is None and feedback is None:
            raise ValueError("TwoDOFController needs a feedforward, a feedback, or both")
        if not np.isfinite(f_act):
            raise ValueError(f"f_act must be finite, got {f_act}")
        if not np.isfinite(f_fric):
            raise ValueError(f"f_fric must be finite, got {f_fric}")
        if friction_mode not in ("constant", "reference"):
            raise ValueError(
                f"friction_mode must be 'constant' or 'reference', got {friction_mode!r}"
            )
        self.feedforward = feedforward
        self.feedback = feedback
        self.f_act = float(f_act)
        self.f_fric = float(f_fric) if feedforward is not None else 0.0
        self.friction_mode = friction_mode
        ref = reference
        if ref is None and feedback is not None:
            ref = getattr(feedback, "reference", None)
        if ref is None and feedforward is not None:
            ref = getattr(feedforward, "reference", None)
        if ref is None:
            raise ValueError("no reference: pass reference= or parts that carry one")
        self.reference = ref
        self.m = int(ref.m)
        for part, label in ((feedforward, "feedforward"), (feedback, "feedback")):
            if part is not None and getattr(part, "m", self.m) != self.m:
                raise ValueError(f"{label} has m = {part.m}, the reference has m = {self.m}")
        fixed = {base for base, _ in LOG_FIELDS}
        # the feedback's own extra signals (e.g. ||w|| of a sampled-data funnel) are kept,
        # after the fixed fields
        self._fb_extra = tuple(
            n for n in (getattr(feedback, "log_names", ()) or ()) if n.split("[")[0] not in fixed
        )
        self.log_names = _log_names(self.m) + self._fb_extra
        self._log = np.zeros(len(self.log_names))
        self._views = self._make_views(self._log)
        self._dt: float | None = None
        self._step = None
        self._ffw_cache: tuple | None = None

    # ---------------------------------------------------------------- python path
    def _make_views(self, buf: np.ndarray) -> dict[str, np.ndarray]:
        views: dict[str, np.ndarray] = {}
        i = 0
        for base, vec in LOG_FIELDS:
            k = self.m if vec else 1
            views[base] = buf[i : i + k]
            i += k
        return views

    def reset(self, t0: float = 0.0, dt: float | None = None) -> None:
        """Reset both parts for a run starting at ``t0`` with period ``dt``.

        Parameters
        ----------
        t0 : float
            Start time of the run in seconds (default 0); passed to the feedforward's
            ``reset`` (when it takes a time) and to the feedback's.
        dt : float or None
            Sampling (control) period in seconds, ``> 0``, passed to the feedback's
            ``reset``; ``None`` (default) leaves it unset.
        """
        self._dt = dt
        self._log[:] = 0.0
        if self.feedforward is not None and hasattr(self.feedforward, "reset"):
            try:
                self.feedforward.reset(t0)
            except TypeError:
                self.feedforward.reset()
        if self.feedback is not None:
            self.feedback.reset(t0, dt)
        self._step = self._bind()

    def _bind(self):
        """Build the per-sample function for this configuration (no lookups per step).

        The feedback's logged signals are not copied: :attr:`last` refers to the
        feedback's own buffers, so a step costs the two compiled calls plus a few
        scalar operations.
        """
        views = self._make_views(self._log)
        fb, ffw, ref = self.feedback, self.feedforward, self.reference
        if fb is not None:
            last = fb.last
            for key in ("y_ref", "e", "psi", "gain", "outside", "u_fb"):
                views[key] = last[key]
            for name in self._fb_extra:
                views[name] = last[name]
        else:
            views["psi"][0] = np.nan
        self._views = views
        u, u_ffw, u_fb, iters = views["u"], views["u_ffw"], views["u_fb"], views["newton_iters"]
        y_ref, e = views["y_ref"], views["e"]
        online = ffw is not None and hasattr(ffw, "solve")
        ffw_step = ffw.step if online else None
        fb_step = fb.step if fb is not None else None
        f_act, f_fric = self.f_act, self.f_fric
        const = self.friction_mode == "constant"
        scalar = self.m == 1
        has_ffw = ffw is not None

        def step(t: float, y: np.ndarray) -> np.ndarray:
            if online:
                r = ffw_step()
                if scalar:
                    u_ffw[0] = r[0]
                else:
                    u_ffw[:] = r
                iters[0] = ffw.last_iterations
            elif has_ffw:
                u_ffw[:] = ffw(t)
            if fb_step is not None:
                fb_step(t, y)
            else:
                y_ref[:] = ref(t)
                np.subtract(y, y_ref, out=e)
            if not has_ffw:
                u[:] = u_fb
                return u
            off = f_fric if const else f_fric * float(np.sign(ref(t)[0]))
            if scalar:
                u[0] = u_fb[0] + f_act * u_ffw[0] + off
            else:
                np.multiply(u_ffw, f_act, out=u)
                np.add(u, u_fb, out=u)
                np.add(u, off, out=u)
            return u

        return step

    def step(self, t: float, y: np.ndarray) -> np.ndarray:
        """Return ``u`` for ``[t, t + dt)`` from the measurement ``y`` at ``t``.

        The returned array is a view of the log buffer, overwritten by the next step.

        Parameters
        ----------
        t : float
            Sampling time in seconds (the online feedforward advances one step per
            call, so calls must follow its grid ``t0, t0 + dt, ...``).
        y : numpy.ndarray, shape (m,)
            Measured output at ``t``.

        Returns
        -------
        numpy.ndarray, shape (m,)
            The input ``u = f_act * u_ffw + f_fric + u_fb`` held on ``[t, t + dt)``.

        Raises
        ------
        RuntimeError
            If :meth:`reset` was never called.
        """
        if self._step is None:
            raise RuntimeError("TwoDOFController.step called before reset()")
        return self._step(t, y)

    @property
    def last(self) -> dict[str, np.ndarray]:
        return self._views

    # -------------------------------------------------------------- compiled path
    def _feedforward_values(self, t_grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The feedforward on the run's grid, solved once per grid and reused.

        The feedforward does not depend on measurements, so repeated runs on the same grid
        (noise-seed repeats, benchmarks) read the same table instead of solving again.
        """
        n = len(t_grid)
        if self.feedforward is None:
            return np.zeros((n, self.m)), np.zeros(n)
        key = (n, float(t_grid[0]), float(t_grid[-1]))
        if self._ffw_cache is None or self._ffw_cache[0] != key:
            u, iters = feedforward_on_grid(self.feedforward, t_grid, self.m)
            u.setflags(write=False)
            iters.setflags(write=False)
            self._ffw_cache = (key, u, iters)
        return self._ffw_cache[1], self._ffw_cache[2]

    def sample_block(self, dt: float) -> SampleBlock | None:
        """Return the combined update as a symbolic block (``None`` if the feedback has none).

        The feedforward enters as exogenous per-sample data: it does not depend on the
        measurements, so solving it before the run gives exactly the inputs the online
        solver computes step by step (same kernel, same grid).

        Parameters
        ----------
        dt : float
            Sampling period in seconds, ``> 0``, passed to the feedback's
            ``sample_block``.
        """
        m = self.m
        fb_block = self.feedback.sample_block(dt) if self.feedback is not None else None
        if self.feedback is not None and fb_block is None:
            return None
        fb_names = fb_block.log_names if fb_block is not None else ()
        n_wfb = fb_block.n_w if fb_block is not None else 0
        n_xfb = fb_block.n_x if fb_block is not None else 0
        n_pfb = fb_block.fn.numel_in(4) if fb_block is not None else 0
        idx = {name: i for i, name in enumerate(fb_names)}
        has_ffw = self.feedforward is not None
        const_fric = self.friction_mode == "constant"

        def body(t, x, y, w, p):
            u_ffw = w[0:m]
            iters = w[m]
            fric_sign = w[m + 1]
            f_act, f_fric = p[0], p[1]
            pfb = p[2 : 2 + n_pfb] if n_pfb else ca.SX(0, 1)
            if fb_block is not None:
                wfb = w[m + 2 : m + 2 + n_wfb] if n_wfb else ca.SX(0, 1)
                x_next, u_fb, lfb = fb_block.fn(t, x, y, wfb, pfb)

                def pick(name, k):
                    names = expand_names(name, k)
                    return ca.vertcat(*[lfb[idx[nm]] for nm in names])

                y_ref, e = pick("y_ref", m), pick("e", m)
                psi, gain, outside = pick("psi", 1), pick("gain", 1), pick("outside", 1)
            else:
                x_next = ca.SX(0, 1)
                u_fb = ca.SX.zeros(m)
                y_ref = w[m + 2 : m + 2 + m]
                e = y - y_ref
                psi, gain, outside = ca.SX(np.nan), ca.SX(0.0), ca.SX(0.0)
            u = u_fb
            if has_ffw:
                u = u + f_act * u_ffw + f_fric * (1.0 if const_fric else fric_sign)
            extra = [lfb[idx[nm]] for nm in self._fb_extra] if fb_block is not None else []
            log = ca.vertcat(y_ref, e, psi, gain, outside, u_ffw, u_fb, u, iters, *extra)
            return x_next, u, log

        def exogenous(t_grid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
            u_ffw, iters = self._feedforward_values(t_grid)
            n = len(t_grid)
            if const_fric:
                sgn = np.ones(n)
            else:
                sgn = np.sign(np.asarray(self.reference(t_grid)).reshape(n, m)[:, 0])
            parts = [u_ffw, iters[:, None], sgn[:, None]]
            if fb_block is not None:
                parts.append(fb_block.exo(t_grid, rng))
            else:
                parts.append(np.asarray(self.reference(t_grid)).reshape(n, m))
            return np.hstack(parts)

        n_w = m + 2 + (n_wfb if fb_block is not None else m)
        p_fb = fb_block.p if fb_block is not None else np.zeros(0)
        return make_block(
            "twodof",
            n_x=n_xfb,
            n_in=m,
            n_w=n_w,
            n_p=2 + n_pfb,
            body=body,
            x0=fb_block.x0 if fb_block is not None else None,
            p=np.concatenate([[self.f_act, self.f_fric], p_fb]),
            log_names=self.log_names,
            exogenous=exogenous,
        )
