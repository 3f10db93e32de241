"""Byrnes–Isidori normal form, zero dynamics, exact inverse."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from servofunnel.core.model import LinearSystem
from servofunnel.core.normal_form import (
    NormalForm,
    NormalFormError,
    byrnes_isidori,
    uniform_relative_degree,
)


# --------------------------------------------------------------- helpers
def invariant_zeros(sys: LinearSystem) -> np.ndarray:
    """Finite generalised eigenvalues of the Rosenbrock pencil (independent reference)."""
    n, m = sys.n, sys.m
    Rm = np.block([[sys.A, sys.B], [sys.C, sys.D]])
    E = np.block([[np.eye(n), np.zeros((n, m))], [np.zeros((m, n)), np.zeros((m, m))]])
    ev = scipy.linalg.eigvals(Rm, E)
    ev = ev[np.isfinite(ev) & (np.abs(ev) < 1e8)]  # infinite ones come out huge
    return ev[np.lexsort((ev.imag, ev.real))]


def assert_same_spectrum(a, b, tol: float) -> None:
    """Each eigenvalue of ``a`` matched to a distinct nearest one of ``b``."""
    a, b = list(np.asarray(a, dtype=complex)), list(np.asarray(b, dtype=complex))
    assert len(a) == len(b), (a, b)
    for ev in a:
        j = int(np.argmin([abs(ev - other) for other in b]))
        assert abs(ev - b[j]) <= tol * (1 + abs(ev)), (ev, b)
        b.pop(j)


def transfer(A, B, C, s):
    return C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B)


def normal_form_realisation(nf: NormalForm):
    """The system in (xi, eta) coordinates, built from R, S, Q, P, Gamma only."""
    m, r, k = nf.m, nf.r, nf.Q.shape[0]
    n = r * m + k
    A = np.zeros((n, n))
    for j in range(r - 1):
        A[j * m : (j + 1) * m, (j + 1) * m : (j + 2) * m] = np.eye(m)
    A[(r - 1) * m : r * m, : r * m] = nf.R
    A[(r - 1) * m : r * m, r * m :] = nf.S
    A[r * m :, : r * m] = nf.P
    A[r * m :, r * m :] = nf.Q
    B = np.zeros((n, m))
    B[(r - 1) * m : r * m] = nf.Gamma
    C = np.zeros((m, n))
    C[:, :m] = np.eye(m)
    return A, B, C


def random_system(rng, n: int, m: int, r: int) -> LinearSystem:
    """Random square system with uniform relative degree r (generically)."""
    A = rng.normal(size=(n, n))
    C = rng.normal(size=(m, n))
    # B orthogonal to C, CA, ..., CA^{r-2}
    rows = [C]
    for _ in range(r - 2):
        rows.append(rows[-1] @ A)
    if r > 1:
        K = scipy.linalg.null_space(np.vstack(rows))
        B = K @ rng.normal(size=(K.shape[1], m))
    else:
        B = rng.normal(size=(n, m))
    return LinearSystem(A, B, C)


# --------------------------------------------------------------- structure
@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    dims=st.sampled_from([(2, 1, 1), (4, 1, 1), (5, 2, 1), (6, 3, 1), (5, 1, 2), (7, 2, 2),
                          (6, 1, 3), (4, 2, 2), (3, 1, 3)]),
)
@example(seed=2291239, dims=(5, 2, 1))  # nearly singular Gamma (see the tolerance below)
def test_random_systems(seed, dims):
    n, m, r = dims
    rng = np.random.default_rng(seed)
    sys = random_system(rng, n, m, r)
    nf = byrnes_isidori(sys)
    assert nf.r == r == uniform_relative_degree(sys)
    assert nf.N.shape == (n - r * m, n)
    np.testing.assert_allclose(nf.N @ sys.B, 0, atol=1e-10)
    # T A T^{-1} has the normal-form structure, with the blocks reported
    Az, Bz, Cz = normal_form_realisation(nf)
    np.testing.assert_allclose(nf.T @ sys.A @ nf.T_inv, Az, atol=1e-8 * (1 + abs(Az).max()))
    np.testing.assert_allclose(nf.T @ sys.B, Bz, atol=1e-9)
    np.testing.assert_allclose(sys.C @ nf.T_inv, Cz, atol=1e-9)
    # same transfer function at random complex frequencies; the normal form is only as well
    # conditioned as the decoupling matrix Gamma and the transformation T (a random draw
    # can make Gamma nearly singular: seed 2291239 gives cond(Gamma) 7e4, cond(T) 2e5 and a
    # relative difference of 1.4e-6), so the tolerance is 10 eps cond(Gamma) cond(T), at
    # least 1e-7
    cond = np.linalg.cond(np.atleast_2d(nf.Gamma)) * np.linalg.cond(nf.T)
    rtol = max(1e-7, 10 * np.finfo(float).eps * cond)
    for s in rng.normal(size=3) + 1j * rng.normal(size=3):
        np.testing.assert_allclose(
            transfer(Az, Bz, Cz, s), transfer(sys.A, sys.B, sys.C, s), rtol=rtol, atol=1e-9
        )
    # zero dynamics = invariant zeros of (A, B, C)
    if n > r * m:
        zeros = nf.zero_dynamics_eigenvalues
        for lam in zeros:  # each one makes the Rosenbrock matrix singular
            ros = np.block([[lam * np.eye(n) - sys.A, -sys.B], [sys.C, np.zeros((m, m))]])
            sv = np.linalg.svd(ros, compute_uv=False)
            assert sv[-1] <= 1e-9 * sv[0]
        if r == 1:  # the QZ pencil is reliable here (m infinite eigenvalues only)
            assert_same_spectrum(zeros, invariant_zeros(sys), 1e-6)
    else:
        assert nf.zero_dynamics_eigenvalues.size == 0
        assert nf.minimum_phase == "minimum phase"


def test_user_basis_gives_same_zeros():
    rng = np.random.default_rng(3)
    sys = random_system(rng, 5, 1, 1)
    nf0 = byrnes_isidori(sys)
    G = rng.normal(size=(4, 4))  # any invertible recombination of a valid basis
    nf1 = byrnes_isidori(sys, basis=G @ nf0.N)
    np.testing.assert_allclose(nf1.N, G @ nf0.N)
    assert_same_spectrum(nf1.zero_dynamics_eigenvalues, nf0.zero_dynamics_eigenvalues, 1e-9)
    np.testing.assert_allclose(nf1.Gamma, nf0.Gamma)
    np.testing.assert_allclose(nf1.Q, G @ nf0.Q @ np.linalg.inv(G), atol=1e-9)


# --------------------------------------------------------------- verdicts
def test_non_minimum_phase():
    # (s - 1) / ((s + 1)(s + 2)) in controllable canonical form
    sys = LinearSystem([[0, 1], [-2, -3]], [0, 1], [-1, 1])
    nf = byrnes_isidori(sys)
    np.testing.assert_allclose(nf.zero_dynamics_eigenvalues, [1.0])
    assert nf.minimum_phase == "non-minimum phase"
    assert not nf.is_minimum_phase


def test_minimum_phase_and_critical():
    mp = byrnes_isidori(LinearSystem([[0, 1], [-2, -3]], [0, 1], [3, 1]))
    np.testing.assert_allclose(mp.zero_dynamics_eigenvalues, [-3.0])
    assert mp.minimum_phase == "minimum phase" and mp.is_minimum_phase
    # zero at s = 0: double integrator with output velocity
    crit = byrnes_isidori(LinearSystem([[0, 1], [0, 0]], [0, 1], [0, 1]))
    np.testing.assert_allclose(crit.zero_dynamics_eigenvalues, [0.0])
    assert crit.minimum_phase == "critical" and not crit.is_minimum_phase
    # undamped oscillator zeros +- i w: critical; one unstable wins over critical
    osc = LinearSystem(
        [[0, 1, 0], [0, 0, 1], [-1, -4, -1]], [0, 0, 1], [4, 0, 1]
    )  # zeros of s^2 + 4 -> +-2i
    nf = byrnes_isidori(osc)
    np.testing.assert_allclose(np.abs(nf.zero_dynamics_eigenvalues.imag), [2, 2], rtol=1e-12)
    assert nf.minimum_phase == "critical"


# --------------------------------------------------------------- errors
def test_errors():
    with pytest.raises(NormalFormError, match="as many outputs as inputs"):
        byrnes_isidori(LinearSystem(np.eye(3), np.ones((3, 2)), [1, 0, 0]))
    with pytest.raises(NormalFormError, match="D = 0"):
        byrnes_isidori(LinearSystem(np.eye(2), [1, 0], [1, 0], [[1.0]]))
    # outputs with relative degrees 1 and 2
    A = np.array([[0, 1, 0], [0, 0, 0], [0, 0, 0]], dtype=float)
    B = np.array([[0, 0], [1, 0], [0, 1]], dtype=float)
    C = np.array([[1, 0, 0], [0, 0, 1]], dtype=float)
    with pytest.raises(NormalFormError, match=r"different relative degrees.*y0: > 1, y1: 1"):
        byrnes_isidori(LinearSystem(A, B, C))
    # singular high-frequency gain
    with pytest.raises(NormalFormError, match=r"high-frequency gain.*singular"):
        byrnes_isidori(LinearSystem(np.eye(3), np.eye(3)[:, :2], [[1, 0, 0], [1, 0, 0]]))
    with pytest.raises(NormalFormError, match="no output depends on the input"):
        byrnes_isidori(LinearSystem(np.eye(2), [1, 0], [0, 1]))
    sys = LinearSystem([[0, 1, 0], [0, 0, 1], [-1, -2, -3]], [0, 0, 1], [1, 1, 1])
    with pytest.raises(NormalFormError, match=r"basis must have shape \(2, 3\)"):
        byrnes_isidori(sys, basis=np.eye(3))
    with pytest.raises(NormalFormError, match="N B = 0"):
        byrnes_isidori(sys, basis=[[1, 0, 0], [0, 0, 1]])
    with pytest.raises(NormalFormError, match="singular"):
        byrnes_isidori(sys, basis=[[1, 1, 0], [2, 2, 0]])
    nf = byrnes_isidori(sys)
    t = np.linspace(0, 1, 5)
    with pytest.raises(NormalFormError, match="strictly increasing"):
        nf.exact_inverse(t[::-1], np.sin, np.cos)
    with pytest.raises(NormalFormError, match="eta0 must have 2 entries"):
        nf.exact_inverse(t, np.sin, np.cos, eta0=[1.0])
    with pytest.raises(NormalFormError, match="must be a callable"):
        nf.exact_inverse(t, np.sin, [np.cos, np.sin])
    with pytest.raises(NormalFormError, match="must return 1 values"):
        nf.exact_inverse(t, lambda s: [s, s], np.cos)


# --------------------------------------------------------------- exact inverse
def test_exact_inverse_closed_form_scalar_zero_dynamics():
    # y' = a y + b eta + g u, eta' = q eta + p y (already in normal form, x = (y, eta))
    a, b, g, q, p = -0.3, 1.7, 2.5, -0.8, 1.2
    sys = LinearSystem([[a, b], [p, q]], [g, 0], [1, 0])
    nf = byrnes_isidori(sys, basis=[[0, 1]])
    np.testing.assert_allclose([nf.R[0, 0], nf.S[0, 0], nf.Q[0, 0], nf.P[0, 0]], [a, b, q, p])
    w, eta0 = 3.0, 0.4
    t = np.linspace(0, 6, 601)
    res = nf.exact_inverse(t, lambda s: np.sin(w * s), lambda s: w * np.cos(w * s), eta0=[eta0])
    # eta' = q eta + p sin(w t): closed form
    eta_p = lambda s: -p * (q * np.sin(w * s) + w * np.cos(w * s)) / (q**2 + w**2)  # noqa: E731
    eta = eta_p(t) + (eta0 - eta_p(0.0)) * np.exp(q * t)
    u = (w * np.cos(w * t) - a * np.sin(w * t) - b * eta) / g
    np.testing.assert_allclose(res.eta[:, 0], eta, atol=1e-10)
    np.testing.assert_allclose(res.u[:, 0], u, atol=1e-10)
    np.testing.assert_allclose(res.x[:, 0], np.sin(w * t), atol=1e-14)


@pytest.mark.parametrize(("n", "m", "r", "seed"), [(4, 1, 1, 0), (5, 2, 1, 1), (6, 2, 2, 2)])
def test_exact_inverse_against_index_reduction(n, m, r, seed):
    """Independent reference: integrate x' = A x + B u with
    u = Gamma^{-1}(y_ref^{(r)} - C A^r x) in the original coordinates."""
    rng = np.random.default_rng(seed)
    # make the zero dynamics stable so forward integration is meaningful
    for _ in range(200):
        sys = random_system(rng, n, m, r)
        nf = byrnes_isidori(sys)
        if nf.is_minimum_phase:
            break
    else:  # pragma: no cover
        pytest.skip("no minimum-phase sample")
    w = np.array([1.0, 1.7])[:m]
    def nth(k: int):
        return lambda s: w**k * np.sin(w * s + k * np.pi / 2)

    derivs = [nth(k) for k in range(r + 1)]
    t = np.linspace(0, 4, 401)
    eta0 = rng.normal(size=n - r * m)
    res = nf.exact_inverse(t, derivs[0], derivs[1] if r == 1 else derivs[1:], eta0=eta0)
    CAr1 = sys.C @ np.linalg.matrix_power(sys.A, r - 1)
    CAr = CAr1 @ sys.A
    G = CAr1 @ sys.B

    def rhs(s, x):
        u = np.linalg.solve(G, derivs[r](s) - CAr @ x)
        return sys.A @ x + sys.B @ u

    x0 = nf.state(np.concatenate([d(0.0) for d in derivs[:r]]), eta0)
    sol = solve_ivp(rhs, (0, 4), x0, t_eval=t, method="DOP853", rtol=1e-12, atol=1e-13)
    u_ref = np.array([np.linalg.solve(G, derivs[r](s) - CAr @ x) for s, x in zip(t, sol.y.T)])
    np.testing.assert_allclose(res.x, sol.y.T, atol=1e-8)
    np.testing.assert_allclose(res.u, u_ref, atol=1e-7 * (1 + abs(u_ref).max()))
    # and the output is the reference
    np.testing.assert_allclose(res.x @ sys.C.T, np.array([derivs[0](s) for s in t]), atol=1e-12)


# --------------------------------------------------------- rigid-body modes
def test_rigid_body_mode_detected_with_reduced_verdict_and_hint():
    """A free chain with a velocity output: 'critical' only through its rigid-body mode."""
    from servofunnel.core.systems import mass_spring_chain

    sys = mass_spring_chain(3, output="first_velocity", anchored=False, damping=0.1).linearize()
    nf = byrnes_isidori(sys)
    assert nf.minimum_phase == "critical"  # the eigenvalue 0 is real: the verdict stays honest
    assert nf.rigid_modes.shape == (6, 1)
    # the mode: all positions shifted equally, at rest
    mode = nf.rigid_modes[:, 0] / nf.rigid_modes[0, 0]
    np.testing.assert_allclose(mode, [1, 1, 1, 0, 0, 0], atol=1e-12)
    assert nf.reduced_minimum_phase == "minimum phase"
    assert "rigid-body mode" in nf.verdict and "reduced: minimum phase" in nf.verdict
    assert "reduce(" in nf.verdict
    red = byrnes_isidori(sys.reduce(nf.reduction()))
    assert red.minimum_phase == "minimum phase" and red.rigid_modes.shape[1] == 0
    # eigenvalues other than the rigid mode's 0 are kept
    np.testing.assert_allclose(
        np.sort_complex(red.zero_dynamics_eigenvalues),
        np.sort_complex(nf.zero_dynamics_eigenvalues[np.abs(nf.zero_dynamics_eigenvalues) > 1e-9]),
        atol=1e-10,
    )


def test_no_rigid_mode_no_hint():
    crit = byrnes_isidori(LinearSystem([[0, 1], [-1, 0], ], [0, 1], [1, 0]))
    assert crit.rigid_modes.shape[1] == 0
    # the double integrator with velocity output: its 0 zero is a rigid mode (position unseen)
    di = byrnes_isidori(LinearSystem([[0, 1], [0, 0]], [0, 1], [0, 1]))
    assert di.rigid_modes.shape[1] == 1 and di.reduced_minimum_phase == "minimum phase"
    osc = byrnes_isidori(LinearSystem([[0, 1, 0], [0, 0, 1], [-1, -4, -1]], [0, 0, 1], [4, 0, 1]))
    assert osc.rigid_modes.shape[1] == 0 and osc.verdict == "critical"
