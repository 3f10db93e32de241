"""Ready-made systems: torsional oscillator (SPEC §5) and mass-spring chain."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from servofunnel.core.model import ModelError
from servofunnel.core.normal_form import byrnes_isidori
from servofunnel.core.systems import (
    TORSIONAL_NOMINAL,
    chain_flat_input,
    chain_flat_state,
    mass_spring_chain,
    torsional_oscillator,
    torsional_reduced_linear,
)

I1, I2, K, D = 0.136, 0.12, 33.6, 0.016
RNG = np.random.default_rng(7)


# ================================================================ torsional
class TestTorsional:
    def test_equations_of_motion(self):
        model = torsional_oscillator()
        assert model.param_names == ("I1", "I2", "k", "d")
        assert dict(zip(model.param_names, model.p_default)) == dict(TORSIONAL_NOMINAL)
        assert model.coordinate_names == ("phi1", "phi2")
        assert model.output_names == ("phi1_dot",)
        acc = model.functions["acc"]
        for _ in range(5):
            q, v, u = RNG.normal(size=2), RNG.normal(size=2), RNG.normal()
            p = model.params(I1=0.2, k=40.0)
            i1, i2, k, d = p
            shaft = k * (q[0] - q[1]) + d * (v[0] - v[1])
            want = [(-shaft + u) / i1, shaft / i2]
            np.testing.assert_allclose(np.asarray(acc(q, v, u, p)).ravel(), want, rtol=1e-14)
            np.testing.assert_allclose(float(model.functions["h"](q, v, p)), v[0])

    def test_angle_output(self):
        model = torsional_oscillator(output="angle")
        assert model.output_names == ("phi1",)
        assert model.relative_degree() == (2,)
        q, v = RNG.normal(size=2), RNG.normal(size=2)
        assert float(model.functions["h"](q, v, model.p_default)) == q[0]

    def test_defaults_are_passed_through(self):
        model = torsional_oscillator(I1=0.2, I2=0.1, k=10.0, d=0.0)
        assert model.p_default.tolist() == [0.2, 0.1, 10.0, 0.0]

    @pytest.mark.parametrize(
        ("kw", "match"),
        [
            ({"I1": 0.0}, "I1 must be finite and > 0"),
            ({"I2": -1.0}, "I2 must be finite and > 0"),
            ({"k": np.nan}, "k must be finite and > 0"),
            ({"d": -0.1}, "d must be finite and >= 0"),
            ({"output": "torque"}, "output must be 'velocity' or 'angle'"),
        ],
    )
    def test_errors(self, kw, match):
        with pytest.raises(ModelError, match=match):
            torsional_oscillator(**kw)

    def test_reduced_linear_is_spec(self):
        sys = torsional_reduced_linear()
        Mr = np.diag([1.0, I1, I2])
        At = np.array([[0, 1, -1], [-K, -D, D], [K, D, -D]])
        Bt = np.array([[0.0], [1.0], [0.0]])
        np.testing.assert_allclose(sys.A, np.linalg.solve(Mr, At), rtol=1e-14, atol=0)
        np.testing.assert_allclose(sys.B, np.linalg.solve(Mr, Bt), rtol=1e-14, atol=0)
        np.testing.assert_array_equal(sys.C, [[0, 1, 0]])
        assert sys.state_names == ("dphi", "phi1_dot", "phi2_dot")
        # other parameters flow through
        s2 = torsional_reduced_linear(I1=0.3, I2=0.2, k=10.0, d=0.5)
        np.testing.assert_allclose(
            s2.A, np.diag([1, 1 / 0.3, 1 / 0.2]) @ [[0, 1, -1], [-10, -0.5, 0.5], [10, 0.5, -0.5]],
            rtol=1e-14,
        )

    def test_torsional_mode(self):
        sys = torsional_reduced_linear()
        ev = sys.eigenvalues()
        # one zero eigenvalue (conserved angular momentum), one lightly damped pair
        assert abs(ev[np.argmin(abs(ev))]) < 1e-12
        pair = ev[np.abs(ev.imag) > 1]
        a = D * (I1 + I2) / (I1 * I2)
        w0sq = K * (I1 + I2) / (I1 * I2)
        np.testing.assert_allclose(pair.real, [-a / 2] * 2, rtol=1e-10)
        np.testing.assert_allclose(np.abs(pair.imag), [np.sqrt(w0sq - a**2 / 4)] * 2, rtol=1e-10)
        f_hz = np.abs(pair.imag[0]) / (2 * np.pi)
        assert f_hz == pytest.approx(3.654, abs=1e-3)  # SPEC: "near 3.6 Hz"

    def test_byrnes_isidori_spec(self):
        nf = byrnes_isidori(torsional_reduced_linear(), basis=[[-1, 0, 0], [0, 0, 1]])
        assert nf.r == 1
        np.testing.assert_allclose(nf.Gamma, [[1 / I1]], rtol=1e-14)
        np.testing.assert_allclose(nf.R, [[-D / I1]], rtol=1e-14)
        np.testing.assert_allclose(nf.S, [[K / I1, D / I1]], rtol=1e-14)
        np.testing.assert_allclose(nf.Q, [[0, 1], [-K / I2, -D / I2]], rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(nf.P, [[-1], [D / I2]], rtol=1e-14)
        zd = nf.zero_dynamics_eigenvalues
        np.testing.assert_allclose(zd.real, [-D / (2 * I2)] * 2, rtol=1e-12)
        np.testing.assert_allclose(
            np.abs(zd.imag), [np.sqrt(K / I2 - (D / (2 * I2)) ** 2)] * 2, rtol=1e-12
        )
        np.testing.assert_allclose(zd, [-0.0667 - 16.733j, -0.0667 + 16.733j], atol=1e-3)
        assert np.abs(zd.imag[0]) / (2 * np.pi) == pytest.approx(2.663, abs=1e-3)  # ~2.7 Hz
        assert nf.minimum_phase == "minimum phase" and nf.is_minimum_phase
        # the default basis gives the same zero dynamics
        nf0 = byrnes_isidori(torsional_reduced_linear())
        np.testing.assert_allclose(np.sort_complex(nf0.zero_dynamics_eigenvalues),
                                   np.sort_complex(zd), rtol=1e-12)

    def test_full_model_is_critical(self):
        """The 4-state model keeps the rigid-body rotation: a zero at s = 0."""
        full = torsional_oscillator().linearize()
        nf = byrnes_isidori(full)
        zd = nf.zero_dynamics_eigenvalues
        assert zd.size == 3
        assert np.min(np.abs(zd)) < 1e-12
        np.testing.assert_allclose(
            np.sort_complex(zd[np.abs(zd) > 1e-6]),
            np.sort_complex(byrnes_isidori(torsional_reduced_linear()).zero_dynamics_eigenvalues),
            rtol=1e-10,
        )
        assert nf.minimum_phase == "critical" and not nf.is_minimum_phase
        # the rigid-body mode shows up in the full linearisation as a double zero
        ev = full.eigenvalues()
        assert np.sum(np.abs(ev) < 1e-6) == 2

    def test_exact_inverse_on_reduced_model_tracks(self):
        """Drive the reduced model with the exact inverse: y follows y_ref."""
        nf = byrnes_isidori(torsional_reduced_linear(), basis=[[-1, 0, 0], [0, 0, 1]])
        sys = torsional_reduced_linear()
        w = 2.0
        yref = lambda t: np.sin(w * t)  # noqa: E731
        yref_dot = lambda t: w * np.cos(w * t)  # noqa: E731
        t = np.linspace(0, 3, 3001)
        inv = nf.exact_inverse(t, yref, yref_dot)
        # input is known on a fine grid: simulate with it linearly interpolated; error
        # is O(dt^2) of the interpolation
        sol = solve_ivp(
            lambda s, x: sys.A @ x + sys.B[:, 0] * np.interp(s, t, inv.u[:, 0]),
            (0, 3), inv.x[0], t_eval=t, rtol=1e-11, atol=1e-12, max_step=1e-3,
        )
        assert np.max(np.abs(sol.y[1] - yref(t))) < 1e-5
        np.testing.assert_allclose(sol.y.T, inv.x, atol=2e-5)
        # exact: u(0) from the closed form (eta(0) = 0, y_ref(0) = 0)
        assert inv.u[0, 0] == pytest.approx(I1 * yref_dot(0.0), abs=1e-14)


# ================================================================ chain
def poly_derivs(coeffs: np.ndarray, t: np.ndarray, order: int) -> np.ndarray:
    P = np.polynomial.Polynomial(coeffs)
    return np.array([P.deriv(k)(t) for k in range(order + 1)])


def trig_derivs(t, order: int, a=(0.3, 0.2), w=(1.1, 2.3)) -> np.ndarray:
    return np.array([
        sum(ai * wi**k * np.sin(wi * t + k * np.pi / 2) for ai, wi in zip(a, w))
        for k in range(order + 1)
    ])


class TestChain:
    def test_equations(self):
        model = mass_spring_chain(3, masses=[1.0, 2.0, 3.0], stiffness=[4.0, 5.0, 6.0],
                                  damping=[0.1, 0.2, 0.3])
        assert model.param_names == ("m1", "m2", "m3", "k1", "k2", "k3", "d1", "d2", "d3")
        assert model.coordinate_names == ("x1", "x2", "x3")
        assert model.output_names == ("x3",)
        x, v, u = RNG.normal(size=3), RNG.normal(size=3), 0.7
        m, k, d = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [0.1, 0.2, 0.3]
        F1 = k[0] * (0 - x[0]) + d[0] * (0 - v[0])
        F2 = k[1] * (x[0] - x[1]) + d[1] * (v[0] - v[1])
        F3 = k[2] * (x[1] - x[2]) + d[2] * (v[1] - v[2])
        want = [(F1 - F2 + u) / m[0], (F2 - F3) / m[1], F3 / m[2]]
        np.testing.assert_allclose(
            np.asarray(model.functions["acc"](x, v, u, model.p_default)).ravel(), want, rtol=1e-14
        )

    def test_free_chain(self):
        model = mass_spring_chain(3, stiffness=2.0, anchored=False)
        assert model.param_names == ("m1", "m2", "m3", "k2", "k3", "d2", "d3")
        ev = model.linearize().eigenvalues()
        assert np.sum(np.abs(ev) < 1e-7) == 2  # rigid-body translation
        assert model.relative_degree() == (6,)

    @pytest.mark.parametrize(
        ("output", "r", "name"),
        [("last_position", 8, "x4"), ("last_velocity", 7, "x4_dot"),
         ("first_position", 2, "x1"), ("first_velocity", 1, "x1_dot")],
    )
    def test_outputs(self, output, r, name):
        model = mass_spring_chain(4, output=output)
        assert model.relative_degree() == (r,)
        assert model.output_names == (name,)
        assert byrnes_isidori(model.linearize()).r == r

    def test_chain_zero_dynamics(self):
        # last position: no zero dynamics; first position: the chain behind mass 1
        # clamped at x1 = 0 rings at the eigenfrequencies of masses 2..n on springs
        assert byrnes_isidori(mass_spring_chain(3).linearize()).Q.size == 0
        nf = byrnes_isidori(mass_spring_chain(2, output="first_position").linearize())
        np.testing.assert_allclose(np.sort(nf.zero_dynamics_eigenvalues.imag), [-1, 1],
                                   atol=1e-12)
        assert nf.minimum_phase == "critical"

    @pytest.mark.parametrize(
        ("kw", "match"),
        [
            ({"n_masses": 0}, "n_masses must be an integer >= 1"),
            ({"n_masses": 2.0}, "n_masses must be an integer >= 1"),
            ({"n_masses": 1, "anchored": False}, "needs n_masses >= 2"),
            ({"masses": [1.0, -1.0]}, r"masses\[1\] must be finite and > 0"),
            ({"stiffness": [1.0, 2.0, 3.0]}, "stiffness must be a scalar or have 2 entries"),
            ({"damping": -0.1}, r"damping\[0\] must be finite and >= 0"),
            ({"output": "middle"}, "output must be one of"),
        ],
    )
    def test_errors(self, kw, match):
        with pytest.raises(ModelError, match=match):
            mass_spring_chain(**kw)

    def test_flat_input_n2_closed_form(self):
        m1, m2, k1, k2 = 1.5, 0.7, 3.0, 2.0
        params = {"m1": m1, "m2": m2, "k1": k1, "k2": k2, "d1": 0.0, "d2": 0.0}
        Y = RNG.normal(size=5)
        x1 = Y[0] + m2 / k2 * Y[2]
        x1dd = Y[2] + m2 / k2 * Y[4]
        assert chain_flat_input(params, Y) == pytest.approx(
            m1 * x1dd + k1 * x1 + k2 * (x1 - Y[0]), rel=1e-14
        )
        q, v = chain_flat_state(params, Y)
        np.testing.assert_allclose(q, [x1, Y[0]], rtol=1e-14)
        np.testing.assert_allclose(v, [Y[1] + m2 / k2 * Y[3], Y[1]], rtol=1e-14)

    def test_flat_input_n1(self):
        assert chain_flat_input({"m1": 2.0, "k1": 3.0}, [1.0, 5.0, 7.0]) == 2.0 * 7 + 3.0

    @pytest.mark.parametrize(("n", "anchored"), [(2, True), (3, True), (3, False)])
    def test_flat_input_drives_chain_along_y(self, n, anchored):
        model = mass_spring_chain(
            n, masses=np.linspace(0.8, 1.4, n), stiffness=np.linspace(2.0, 3.0, n - (not anchored)),
            anchored=anchored,
        )
        params = dict(zip(model.param_names, model.p_default))
        T = 8.0
        t = np.linspace(0, T, 161)
        U = lambda s: chain_flat_input(model, trig_derivs(s, 2 * n))  # noqa: E731
        q0, v0 = chain_flat_state(params, trig_derivs(0.0, 2 * n))
        ode = model.functions["ode"]
        sol = solve_ivp(
            lambda s, x: np.asarray(ode(x, U(s), model.p_default)).ravel(),
            (0, T), np.concatenate([q0, v0]), t_eval=t, method="DOP853",
            rtol=1e-10, atol=1e-12,
        )
        assert sol.success
        np.testing.assert_allclose(sol.y[n - 1], trig_derivs(t, 0)[0], atol=1e-7)
        # all states follow the flat parametrisation
        q, v = chain_flat_state(params, trig_derivs(t, 2 * n))
        np.testing.assert_allclose(sol.y[:n], q, atol=1e-7)
        np.testing.assert_allclose(sol.y[n:], v, atol=1e-7)

    def test_flat_input_matches_normal_form_inverse(self):
        """Two independent inversions agree: flatness recursion and Byrnes–Isidori (r = 2n)."""
        n = 3
        model = mass_spring_chain(n, masses=[1.0, 0.5, 2.0], stiffness=[1.5, 2.5, 0.8])
        nf = byrnes_isidori(model.linearize())
        assert nf.r == 2 * n and nf.Q.size == 0
        coeffs = RNG.normal(size=9)
        t = np.linspace(0, 2, 21)
        P = np.polynomial.Polynomial(coeffs)
        derivs = [P.deriv(k) for k in range(1, 2 * n + 1)]
        inv = nf.exact_inverse(t, P, derivs)
        u_flat = chain_flat_input(model, poly_derivs(coeffs, t, 2 * n))
        np.testing.assert_allclose(inv.u[:, 0], u_flat, rtol=1e-9, atol=1e-9)
        q, v = chain_flat_state(model, poly_derivs(coeffs, t, 2 * n))
        np.testing.assert_allclose(inv.x, np.vstack([q, v]).T, rtol=1e-9, atol=1e-9)

    def test_flat_input_errors(self):
        with pytest.raises(ModelError, match=r"undamped chain only; got d2 = 0.1"):
            chain_flat_input({"m1": 1, "m2": 1, "k1": 1, "k2": 1, "d2": 0.1}, np.zeros(5))
        with pytest.raises(ModelError, match=r"y_derivs must hold .* \(5 rows\)"):
            chain_flat_input({"m1": 1, "m2": 1, "k2": 1}, np.zeros(4))
        with pytest.raises(ModelError, match="k2 must be > 0"):
            chain_flat_input({"m1": 1, "m2": 1, "k1": 1}, np.zeros(5))
        with pytest.raises(ModelError, match="contain the masses"):
            chain_flat_input({"k1": 1}, np.zeros(3))


# ------------------------------------------------------------------ cranes
class TestCranes:
    """The planar crane (issue 17): flat inverse, servo-constraint feedforward, refusals."""

    @staticmethod
    def ref():
        from servofunnel.core.reference import PolynomialTransition

        return PolynomialTransition([0.0, -0.5], [1.0, -0.3], 0.0, 3.0)

    def test_flat_inverse_drives_the_model_onto_the_reference(self):
        """Independent: the flat input, integrated through the model by scipy, tracks."""
        from scipy.integrate import solve_ivp

        from servofunnel.core.systems import planar_crane, planar_crane_flat

        model = planar_crane()
        ref = self.ref()

        def flat(t):
            Y = np.stack([np.asarray(ref(t, k), dtype=float) for k in range(5)])
            return planar_crane_flat(model, Y)

        q0, v0, _ = flat(0.0)
        np.testing.assert_allclose(q0, model.q0, atol=1e-12)  # rest: T = ml g, L = 0.5
        ode = model.functions["ode"]
        p = model.p_default
        sol = solve_ivp(
            lambda t, x: np.asarray(ode(x, flat(t)[2], p), dtype=float).reshape(-1),
            (0.0, 3.5), np.concatenate([q0, v0]), rtol=1e-11, atol=1e-12, method="DOP853",
            dense_output=True,
        )
        ts = np.linspace(0.0, 3.5, 36)
        h = model.functions["h"]
        for t in ts:
            x = sol.sol(t)
            y = np.asarray(h(x[:4], x[4:], p), dtype=float).reshape(-1)
            np.testing.assert_allclose(y, ref(t), atol=1e-7)

    def test_relative_degree_and_refusal_without_extension(self):
        from servofunnel.core.feedforward import IllPosedOutput, ServoConstraintFeedforward
        from servofunnel.core.systems import planar_crane

        assert planar_crane().relative_degree() == (4, 4)
        with pytest.raises(IllPosedOutput, match="planar_crane_unextended"):
            ServoConstraintFeedforward(planar_crane(extended=False), self.ref(), 1e-3)
        with pytest.raises(ModelError, match="ml must be finite and > 0"):
            planar_crane(ml=-1.0)

    def test_feedforward_matches_the_flat_inverse(self):
        """Exact to rounding at 1 kHz and finer (flat: no truncation error), Newton converges."""
        from servofunnel.core.feedforward import ServoConstraintFeedforward
        from servofunnel.core.systems import planar_crane, planar_crane_flat

        model = planar_crane()
        ref = self.ref()
        for method, dt in (("bdf2", 1e-3), ("euler", 2.5e-4)):
            ff = ServoConstraintFeedforward(model, ref, dt, method=method)
            assert ff.relative_degree == (4, 4) and ff.formulation == "projected"
            tr = ff.solve(4.0)
            assert tr.converged.all() and tr.well_posed.all()
            Y = np.stack([ref(tr.t + dt, k).T for k in range(5)])
            q, _, u = planar_crane_flat(model, Y)
            peak = np.abs(u).max(axis=1)  # 1.45 N, 1.57 N/s^2
            err = np.abs(tr.u - u.T).max(axis=0)
            assert np.all(err < 1e-8 * peak), err  # measured <= 1.3e-10
            # the winch's tension command is the coordinate T of the solution
            np.testing.assert_allclose(tr.q[1:, 3], q[3, :-1], atol=1e-9)
