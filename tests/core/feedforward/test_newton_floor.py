"""The Newton convergence test's rounding floor (issue 20: the three-mass chain's stall).

The constraint rows of the servo-constraint residual are scaled by ``1 + |y_ref^(j)|``,
while their terms can be far larger: the three-mass chain's third output derivative has
coefficients ``k1 k2 / (J2 J3) ~ 7.5e4`` on angles that grow without bound, and at ``t ~
3.6`` s its rounding floor passed the default ``tol = 1e-10`` (Newton stalled for 10
iterations at ``||F||_S = 2.3e-10``). A row at the rounding level of its own evaluation,
``|F_i| <= FLOOR eps (|J| |z|)_i``, now counts as converged.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.core.feedforward import NewtonFailure, ServoConstraintFeedforward
from servofunnel.core.feedforward.newton import FLOOR, at_floor
from servofunnel.core.reference import PolynomialTransition
from servofunnel.core.systems import three_mass_chain

REF = PolynomialTransition(0.0, 10.0, 0.0, 4.0)  # the shipped file's reference


@pytest.mark.parametrize("method", ["euler", "bdf2"])
def test_three_mass_chain_converges_with_the_default_tolerance(method):
    """Before the floor: NewtonFailure at t = 3.604 s (Euler), 3.6 s region (BDF2)."""
    model = three_mass_chain()
    runs = {}
    for backend in ("c", "python"):
        ff = ServoConstraintFeedforward(model, REF, 1e-3, method=method, backend=backend)
        runs[backend] = tr = ff.solve(8.0, estimate_error=False)
        assert tr.converged.all()
        assert tr.iterations.max() <= 2  # a linear model: one update, no stalling
        assert np.abs(tr.q).max() > 30.0  # far past the angles where it stalled (16 rad)
    # the stalled rows are accepted at their floor: ||F||_S above tol at some steps
    assert runs["c"].residual.max() > 1e-10
    # the two backends agree to rounding (measured 8.7e-12 on |u| <= 1.77)
    np.testing.assert_allclose(runs["c"].u, runs["python"].u, rtol=0, atol=5e-11)


def test_a_real_non_convergence_is_still_reported_with_time_and_values():
    """A nonlinear model stopped after one update is above its floor: NewtonFailure."""
    from tests.core.feedforward.test_servo import pendulum

    ref = PolynomialTransition(0.0, 3.0, 0.0, 0.5)
    for backend in ("c", "python"):
        ff = ServoConstraintFeedforward(pendulum(), ref, 0.02, max_iter=1, backend=backend)
        with pytest.raises(NewtonFailure, match=r"t = \S+ s failed .*scaled residual") as info:
            ff.solve(1.0)
        err = info.value
        assert err.iterations == 1 and err.residual > 1e-10 and 0 < err.t < 0.5
        assert f"t = {err.t:.9g} s" in str(err)


def _rows(seed: int, k: int):
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((k, k)) * 10.0 ** rng.integers(-3, 6, size=(k, k))
    z = rng.standard_normal(k) * 10.0 ** rng.integers(-2, 4, size=k)
    # b = J z exactly (rationals), then rounded once: z is the rounded exact root of J z = b
    b = np.array(
        [float(sum(Fraction(J[i, j]) * Fraction(z[j]) for j in range(k))) for i in range(k)]
    )
    return J, z, b


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(2, 12))
def test_floor_admits_the_rounded_root_and_rejects_a_relative_error_of_1e_10(seed, k):
    J, z, b = _rows(seed, k)
    S = np.full(k, 1e-300)  # the tol S_i test passes nothing: the floor alone decides
    tol = 1e-13
    F = J @ z - b  # evaluated in floating point at the root
    assert at_floor(F, S, J, z, tol)  # the rounding floor is attainable (gamma_k < FLOOR eps)
    zp = z * (1.0 + 1e-10 * np.where(np.arange(k) % 2, 1.0, -1.0))
    assert not at_floor(J @ zp - b, S, J, zp, tol)
    assert at_floor(J @ zp - b, np.full(k, 1e300), J, zp, tol)  # within tol S: accepted
    assert not at_floor(F, S, J, z, 1e-15)  # a tolerance below FLOOR eps: the floor is off
    assert FLOOR * np.finfo(float).eps < 1e-13
