"""Stable inversion (issue 15): the BVP against an independent non-causal inverse.

The exact stable inverse of the linear relocated-output torsional oscillator
(``y = phi1' + 2 (phi2' - phi1')``, non-minimum phase, zero dynamics eigenvalues
``-16.7, 0, +16.8``) is computed in the frequency domain: ``u = F^-1[ G(i w)^-1 / (i w)
F[y_ref']]`` on a padded grid (``y_ref'`` has compact support, so the circular
convolution is the bilateral one), ``G(s) = C (s I - A)^-1 B`` from the linearisation.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from servofunnel.core.feedforward import ServoConstraintFeedforward, UnstableZeroDynamics
from servofunnel.core.feedforward.stable_inversion import StableInversionFeedforward
from servofunnel.core.reference import PolynomialTransition
from tests.core.feedforward.test_servo import relocated

REF = PolynomialTransition(0.0, 1.0, 0.0, 2.0)


def exact_stable_inverse(model, t: np.ndarray) -> np.ndarray:
    lin = model.linearize()
    A, B, C = lin.A, lin.B, lin.C
    h, T0, T1 = 1e-4, -10.0, 12.0
    tf = T0 + np.arange(round((T1 - T0) / h)) * h
    w = 2 * np.pi * np.fft.fftfreq(tf.size, h)
    w[0] = 1e-9  # G^-1(s) / s is finite at 0 (the rigid-body mode)
    n = A.shape[0]
    M = 1j * w[:, None, None] * np.eye(n)[None] - A[None]
    rhs = np.broadcast_to(B[:, 0], (w.size, n))[..., None]
    G = np.einsum("j,kj->k", C[0], np.linalg.solve(M, rhs)[..., 0])
    u = np.real(np.fft.ifft(np.fft.fft(REF(tf, 1)[:, 0]) / (G * 1j * w)))
    return np.interp(t, tf, u)


@pytest.mark.parametrize(("method", "ratio"), [("euler", 2.0), ("bdf2", 4.0)])
def test_bvp_converges_to_the_exact_stable_inverse(method, ratio):
    model = relocated(2.0)
    errs = []
    for dt in (2e-3, 1e-3, 5e-4):
        si = StableInversionFeedforward(model, REF, dt, t0=0.0, tf=2.0, method=method,
                                        t_pre=1.5, t_post=1.5)
        tr = si.solve()
        assert tr.t[0] == pytest.approx(-1.5) and tr.t[-1] + dt == pytest.approx(3.5)
        errs.append(float(np.max(np.abs(tr.u[:, 0] - exact_stable_inverse(model, tr.t + dt)))))
    print(f"stable inversion {method}: {errs}")  # euler 6.3e-4 .. 1.6e-4, bdf2 4.1e-6 .. 2.6e-7
    for coarse, fine in itertools.pairwise(errs):
        assert coarse / fine == pytest.approx(ratio, rel=0.02)


def test_truncation_falls_exponentially_with_the_intervals():
    """The boundary conditions are exact for a linear model and a rest-to-rest reference; what
    is truncated is the input before t0 - T_pre (and after tf + T_post) that the table does
    not hold, about exp(-|Re lambda| T) of the peak."""
    model = relocated(2.0)
    tt = np.arange(-10.0, 12.0, 1e-3)
    u_all = exact_stable_inverse(model, tt)
    errs = []
    Ts = (0.05, 0.1, 0.15)
    for T in Ts:
        si = StableInversionFeedforward(model, REF, 5e-4, t0=0.0, tf=2.0, method="bdf2",
                                        t_pre=T, t_post=T)
        tr = si.solve()
        inside = np.max(np.abs(tr.u[:, 0] - exact_stable_inverse(model, tr.t + 5e-4)))
        assert inside < 3e-7  # the discretisation error of BDF2 at 2 kHz, whatever T
        missing = np.abs(u_all[(tt < tr.t[0]) | (tt > tr.t[-1] + 5e-4)]).max()
        errs.append(float(missing))
        assert si.truncation == pytest.approx(np.exp(-16.8 * T) + np.exp(-16.6667 * T), rel=1e-3)
    print(f"truncation: {errs}")
    # each 0.05 s more divides the missing input by about exp(16.7 * 0.05) = 2.3
    for coarse, fine in itertools.pairwise(errs):
        assert coarse / fine == pytest.approx(np.exp(16.7 * 0.05), rel=0.1)


def test_default_intervals_and_bounded_input_where_forward_refuses():
    model = relocated(2.0)
    with pytest.raises(UnstableZeroDynamics):
        ServoConstraintFeedforward(model, REF, 1e-3)
    si = StableInversionFeedforward(model, REF, 1e-3, t0=0.0, tf=2.0)
    assert si.t_pre == pytest.approx(8 / 16.8) and si.t_post == pytest.approx(8 / 16.6667, rel=1e-4)
    tr = si.solve()
    u = tr.u[:, 0]
    assert abs(u[0]) < 1e-6 and abs(u[-1]) < 1e-6  # at rest at both ends
    assert np.abs(u[tr.t < 0]).max() > 1e-5  # pre-actuation: the input starts before t0
    assert np.abs(u).max() < 1.0


def test_arguments():
    model = relocated(2.0)
    with pytest.raises(ValueError, match="t0 < tf"):
        StableInversionFeedforward(model, REF, 1e-3, t0=2.0, tf=1.0)
    with pytest.raises(ValueError, match="t_pre must be"):
        StableInversionFeedforward(model, REF, 1e-3, t0=0.0, tf=2.0, t_pre=-1.0)
    with pytest.raises(ValueError, match="method must be"):
        StableInversionFeedforward(model, REF, 1e-3, t0=0.0, tf=2.0, method="rk4")
