"""MultibodyModel: validation, linearisation, relative degree, sympy front ends."""

from __future__ import annotations

import sys

import casadi as ca
import numpy as np
import pytest
import sympy as sp
from sympy.physics import mechanics as me

from servofunnel.core.model import LinearSystem, ModelError, MultibodyModel
from servofunnel.core.systems import mass_spring_chain, torsional_oscillator

RNG = np.random.default_rng(20240611)


# ---------------------------------------------------------------- helpers
def pendulum(c: float = 0.3) -> MultibodyModel:
    """Damped pendulum m l^2 q'' = -m g l sin q - c q' + u, y = q."""
    q, v, u = ca.SX.sym("q", 1), ca.SX.sym("v", 1), ca.SX.sym("u", 1)
    m, l, g, cc = (ca.SX.sym(s) for s in ("m", "l", "g", "c"))
    return MultibodyModel(
        q, v, u, m * l**2, -m * g * l * ca.sin(q) - cc * v, 1, q,
        params=[(m, 0.7), (l, 0.4), (g, 9.81), (cc, c)],
    )


def cart_pendulum_casadi() -> MultibodyModel:
    """Cart (x) with a point-mass pendulum (theta from hanging down), force on the cart."""
    q, v, u = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("F")
    mc, mp, l, g = (ca.SX.sym(s) for s in ("mc", "mp", "l", "g"))
    th, thd = q[1], v[1]
    M = ca.blockcat([[mc + mp, mp * l * ca.cos(th)], [mp * l * ca.cos(th), mp * l**2]])
    f = ca.vertcat(mp * l * ca.sin(th) * thd**2, -mp * g * l * ca.sin(th))
    h = q[0] + l * ca.sin(th)
    return MultibodyModel(
        q, v, u, M, f, ca.vertcat(1, 0), h,
        params=[(mc, 1.3), (mp, 0.4), (l, 0.6), (g, 9.81)],
    )


def _base():
    q, v, u = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("u", 1)
    return q, v, u


# ---------------------------------------------------------------- validation
class TestValidation:
    def test_wrong_shapes(self):
        q, v, u = _base()
        with pytest.raises(ModelError, match=r"M must have shape \(2, 2\)"):
            MultibodyModel(q, v, u, ca.SX.eye(3), ca.SX.zeros(2), ca.vertcat(1, 0), q[0])
        with pytest.raises(ModelError, match=r"f must have shape \(2, 1\)"):
            MultibodyModel(q, v, u, ca.SX.eye(2), ca.SX.zeros(3), ca.vertcat(1, 0), q[0])
        with pytest.raises(ModelError, match=r"B must have shape \(2, 1\)"):
            MultibodyModel(q, v, u, ca.SX.eye(2), ca.SX.zeros(2), ca.SX.ones(3), q[0])
        with pytest.raises(ModelError, match=r"v must have shape \(2, 1\)"):
            MultibodyModel(q, ca.SX.sym("w", 3), u, ca.SX.eye(2), ca.SX.zeros(2), [1, 0], q[0])
        with pytest.raises(ModelError, match="at least one output"):
            MultibodyModel(q, v, u, ca.SX.eye(2), ca.SX.zeros(2), [1, 0], ca.SX(0, 1))
        with pytest.raises(ModelError, match=r"pure casadi.SX symbols"):
            MultibodyModel(2 * q, v, u, ca.SX.eye(2), ca.SX.zeros(2), [1, 0], q[0])
        with pytest.raises(ModelError, match=r"q0 must have shape \(2, 1\)"):
            MultibodyModel(q, v, u, ca.SX.eye(2), ca.SX.zeros(2), [1, 0], q[0], q0=[0, 0, 0])

    def test_non_symmetric_mass_matrix(self):
        q, v, u = _base()
        M = ca.blockcat([[1, 0.5], [0, 1]])
        with pytest.raises(ModelError, match="not symmetric"):
            MultibodyModel(q, v, u, M, ca.SX.zeros(2), [1, 0], q[0])

    def test_indefinite_mass_matrix_at_q0(self):
        q, v, u = _base()
        M = ca.diag(ca.vertcat(1, ca.cos(q[1])))
        # fine at q0 = 0 ...
        MultibodyModel(q, v, u, M, ca.SX.zeros(2), [1, 0], q[0])
        # ... indefinite at q0 = (0, pi)
        with pytest.raises(ModelError, match=r"not positive definite.*smallest eigenvalue -1"):
            MultibodyModel(q, v, u, M, ca.SX.zeros(2), [1, 0], q[0], q0=[0.0, np.pi])
        # and singular counts as not definite
        with pytest.raises(ModelError, match="not positive definite"):
            MultibodyModel(q, v, u, M, ca.SX.zeros(2), [1, 0], q[0], q0=[0.0, np.pi / 2 + 1e-17])

    def test_unknown_symbol(self):
        q, v, u = _base()
        k = ca.SX.sym("k_undeclared")
        with pytest.raises(ModelError, match=r"'k_undeclared'.*neither"):
            MultibodyModel(q, v, u, ca.SX.eye(2), ca.vertcat(-k * q[0], 0), [1, 0], q[0])

    @pytest.mark.parametrize(
        ("which", "match"),
        [
            ("M_v", "M may depend on q"),
            ("M_u", "M may depend on q"),
            ("B_v", "B may depend on q"),
            ("f_u", "f must not depend on u"),
            ("h_u", "h must not depend on u"),
        ],
    )
    def test_forbidden_dependencies(self, which, match):
        q, v, u = _base()
        M, f, B, h = ca.SX.eye(2), ca.SX.zeros(2), ca.vertcat(1, 0), q[0]
        if which == "M_v":
            M = ca.diag(ca.vertcat(1 + v[0] ** 2, 1))
        elif which == "M_u":
            M = ca.diag(ca.vertcat(1 + u**2, 1))
        elif which == "B_v":
            B = ca.vertcat(1 + v[1], 0)
        elif which == "f_u":
            f = ca.vertcat(u, 0)
        else:
            h = q[0] + u
        with pytest.raises(ModelError, match=match):
            MultibodyModel(q, v, u, M, f, B, h)

    def test_parameter_errors(self):
        q, v, u = _base()
        k = ca.SX.sym("k")
        args = (q, v, u, ca.SX.eye(2), ca.vertcat(-k * q[0], 0), [1, 0], q[0])
        with pytest.raises(ModelError, match=r"params\[0\] must be a pair"):
            MultibodyModel(*args, params=[k])
        with pytest.raises(ModelError, match=r"params\[0\] \(k\) must be finite"):
            MultibodyModel(*args, params=[(k, np.inf)])
        with pytest.raises(ModelError, match=r"params\[0\] must be a scalar casadi.SX symbol"):
            MultibodyModel(*args, params=[(2 * k, 1.0)])
        model = MultibodyModel(*args, params=[(k, 3.0)])
        assert model.params(k=5.0).tolist() == [5.0]
        assert model.p_default.tolist() == [3.0]
        with pytest.raises(ModelError, match=r"unknown parameter 'kk'.*known: \['k'\]"):
            model.params(kk=1.0)
        with pytest.raises(ModelError, match="parameter vector must have 1 entries"):
            model.linearize(p=[1.0, 2.0])

    def test_name_lengths(self):
        q, v, u = _base()
        with pytest.raises(ModelError, match="coordinate_names must have 2 entries, got 1"):
            MultibodyModel(
                q, v, u, ca.SX.eye(2), ca.SX.zeros(2), [1, 0], q[0], coordinate_names=["a"]
            )
        with pytest.raises(ModelError, match="output_names must have 1 entries, got 2"):
            MultibodyModel(
                q, v, u, ca.SX.eye(2), ca.SX.zeros(2), [1, 0], q[0], output_names=["a", "b"]
            )


# ---------------------------------------------------------------- LinearSystem
class TestLinearSystem:
    def test_shapes_defaults_and_errors(self):
        s = LinearSystem(np.eye(3), [1, 0, 0], [0, 1, 0])
        assert s.B.shape == (3, 1) and s.C.shape == (1, 3) and s.D.shape == (1, 1)
        assert s.state_names == ("x0", "x1", "x2") and s.input_names == ("u0",)
        assert (s.n, s.m, s.n_out) == (3, 1, 1)
        assert not s.A.flags.writeable
        with pytest.raises(ModelError, match="A must be square"):
            LinearSystem(np.ones((2, 3)), [1, 0], [1, 0])
        with pytest.raises(ModelError, match="B must have 2 rows"):
            LinearSystem(np.eye(2), np.ones((3, 1)), [1, 0])
        with pytest.raises(ModelError, match="C must have 2 columns"):
            LinearSystem(np.eye(2), [1, 0], np.ones((1, 3)))
        with pytest.raises(ModelError, match="A must have finite entries"):
            LinearSystem(np.array([[np.nan]]), [1], [1])
        with pytest.raises(ModelError, match="state_names must have 2 entries"):
            LinearSystem(np.eye(2), [1, 0], [1, 0], state_names=("a",))

    def test_eigenvalues_sorted(self):
        A = np.diag([3.0, -1.0, 0.5])
        assert LinearSystem(A, [1, 1, 1], [1, 0, 0]).eigenvalues().real.tolist() == [-1, 0.5, 3]

    def test_to_statespace(self):
        control = pytest.importorskip("control")
        s = torsional_oscillator().linearize()
        ss = s.to_statespace()
        assert isinstance(ss, control.StateSpace)
        np.testing.assert_array_equal(ss.A, s.A)
        np.testing.assert_array_equal(ss.B, s.B)
        assert ss.state_labels == ["phi1", "phi2", "phi1_dot", "phi2_dot"]
        assert ss.output_labels == ["phi1_dot"] and ss.input_labels == ["torque"]

    def test_to_statespace_without_control(self, monkeypatch):
        monkeypatch.setitem(sys.modules, "control", None)
        with pytest.raises(ImportError, match="pip install control"):
            LinearSystem(np.eye(1), [1], [1]).to_statespace()

    def test_reduce_errors(self):
        s = torsional_oscillator().linearize()
        with pytest.raises(ModelError, match="not invariant under A"):
            s.reduce([[1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        with pytest.raises(ModelError, match="full row rank"):
            s.reduce([[1, -1, 0, 0], [2, -2, 0, 0]])
        with pytest.raises(ModelError, match=r"W must have shape \(k, 4\)"):
            s.reduce(np.eye(3))
        angle = torsional_oscillator(output="angle").linearize()
        with pytest.raises(ModelError, match="output C sees the kernel"):
            angle.reduce([[1, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


# ---------------------------------------------------------------- linearize
class TestLinearize:
    def test_pendulum_closed_form(self):
        model = pendulum()
        m, l, g, c = model.p_default
        for q0 in (0.0, 0.8, np.pi):
            lin = model.linearize(q0=[q0], v0=[1.7], u0=[0.4])
            J = m * l**2
            np.testing.assert_allclose(
                lin.A, [[0, 1], [-g / l * np.cos(q0), -c / J]], rtol=1e-14, atol=1e-14
            )
            np.testing.assert_allclose(lin.B, [[0], [1 / J]], rtol=1e-14)
            np.testing.assert_array_equal(lin.C, [[1, 0]])
            np.testing.assert_array_equal(lin.D, [[0]])
        assert lin.state_names == ("q0", "q0_dot")

    def test_parameters_enter(self):
        model = pendulum()
        lin = model.linearize(p=model.params(l=0.8, c=0.0))
        np.testing.assert_allclose(lin.A, [[0, 1], [-9.81 / 0.8, 0]], rtol=1e-14)

    def test_cart_pendulum_against_finite_differences(self):
        model = cart_pendulum_casadi()
        ode = model.functions["ode"]
        for _ in range(3):
            x0 = RNG.normal(size=4)
            u0 = RNG.normal(size=1)
            lin = model.linearize(q0=x0[:2], v0=x0[2:], u0=u0)
            eps = 1e-6
            A_fd = np.column_stack([
                (np.asarray(ode(x0 + eps * e, u0, model.p_default))
                 - np.asarray(ode(x0 - eps * e, u0, model.p_default))).ravel() / (2 * eps)
                for e in np.eye(4)
            ])
            B_fd = (np.asarray(ode(x0, u0 + eps, model.p_default))
                    - np.asarray(ode(x0, u0 - eps, model.p_default))).ravel() / (2 * eps)
            np.testing.assert_allclose(lin.A, A_fd, atol=1e-7)
            np.testing.assert_allclose(lin.B[:, 0], B_fd, atol=1e-7)
            # output y = x + l sin(theta)
            l = model.p_default[2]
            np.testing.assert_allclose(lin.C, [[1, l * np.cos(x0[1]), 0, 0]], rtol=1e-14)

    def test_point_errors(self):
        model = pendulum()
        with pytest.raises(ModelError, match=r"u0 must have shape \(1, 1\)"):
            model.linearize(u0=[1, 2])
        with pytest.raises(ModelError, match=r"v0 must have shape \(1, 1\)"):
            model.linearize(v0=[1, 2])


# ---------------------------------------------------------------- relative degree
class TestRelativeDegree:
    def test_torsional(self):
        assert torsional_oscillator().relative_degree() == (1,)
        assert torsional_oscillator(output="angle").relative_degree() == (2,)

    def test_vector_output(self):
        q, v, u = _base()
        k = ca.SX.sym("k")
        f = ca.vertcat(-k * (q[0] - q[1]), k * (q[0] - q[1]))
        model = MultibodyModel(
            q, v, u, ca.SX.eye(2), f, [1, 0], ca.vertcat(q[0], v[0], q[1], v[1]),
            params=[(k, 2.0)],
        )
        assert model.relative_degree() == (2, 1, 4, 3)
        # with k = 0 the second mass never feels the input
        with pytest.raises(ModelError, match=r"output 'y2'.*no relative degree"):
            model.relative_degree(p=[0.0])

    @pytest.mark.parametrize("n", [1, 2, 3, 4])
    def test_chain_is_2n(self, n):
        assert mass_spring_chain(n).relative_degree() == (2 * n,)

    def test_point_dependence(self):
        q, v, u = ca.SX.sym("q", 1), ca.SX.sym("v", 1), ca.SX.sym("u", 1)
        model = MultibodyModel(q, v, u, 1, 0, ca.cos(q), v, output_names=["speed"])
        assert model.relative_degree() == (1,)
        with pytest.raises(ModelError, match=r"output 'speed'.*first 3 time derivatives"):
            model.relative_degree(q0=[np.pi / 2])

    def test_nonlinear_cart_pendulum(self):
        # y = x + l sin(theta): y'' depends on F through M^{-1} (generically)
        assert cart_pendulum_casadi().relative_degree(q0=[0.0, 0.3]) == (2,)


# ---------------------------------------------------------------- sympy front ends
def _compare(model_a: MultibodyModel, model_b: MultibodyModel, n_points: int = 5) -> None:
    assert model_a.n == model_b.n and model_a.m == model_b.m
    for _ in range(n_points):
        q = RNG.normal(size=model_a.n)
        v = RNG.normal(size=model_a.n)
        p = model_a.p_default * RNG.uniform(0.5, 1.5, size=model_a.p_default.size)
        for key, args in (("M", (q, p)), ("f", (q, v, p)), ("B", (q, p)), ("h", (q, v, p))):
            np.testing.assert_allclose(
                np.asarray(model_a.functions[key](*args)),
                np.asarray(model_b.functions[key](*args)),
                rtol=1e-12, atol=1e-12, err_msg=key,
            )


def _kane_torsional():
    t = me.dynamicsymbols._t
    phi1, phi2, w1, w2 = me.dynamicsymbols("phi1 phi2 w1 w2")
    T = me.dynamicsymbols("T")
    I1, I2, k, d = sp.symbols("I1 I2 k d")
    N = me.ReferenceFrame("N")
    A = N.orientnew("A", "Axis", (phi1, N.z))
    Bf = N.orientnew("B", "Axis", (phi2, N.z))
    A.set_ang_vel(N, w1 * N.z)
    Bf.set_ang_vel(N, w2 * N.z)
    O = me.Point("O")
    O.set_vel(N, 0)
    body1 = me.RigidBody("disk1", O, A, 1, (me.inertia(A, 0, 0, I1), O))
    body2 = me.RigidBody("disk2", O, Bf, 1, (me.inertia(Bf, 0, 0, I2), O))
    shaft = k * (phi1 - phi2) + d * (w1 - w2)
    loads = [(A, (T - shaft) * N.z), (Bf, shaft * N.z)]
    kane = me.KanesMethod(
        N, q_ind=[phi1, phi2], u_ind=[w1, w2],
        kd_eqs=[phi1.diff(t) - w1, phi2.diff(t) - w2],
    )
    kane.kanes_equations([body1, body2], loads)
    return kane, (phi1, phi2, w1, w2, T), (I1, I2, k, d)


class TestFromSympy:
    def test_cart_pendulum_plain_symbols(self):
        x, th, xd, thd, F = sp.symbols("x theta x_dot theta_dot F")
        mc, mp, l, g = sp.symbols("mc mp l g")
        M = sp.Matrix([[mc + mp, mp * l * sp.cos(th)], [mp * l * sp.cos(th), mp * l**2]])
        f = sp.Matrix([mp * l * sp.sin(th) * thd**2, -mp * g * l * sp.sin(th)])
        model = MultibodyModel.from_sympy(
            [x, th], [xd, thd], [F], M, f, sp.Matrix([1, 0]), [x + l * sp.sin(th)],
            params={mc: 1.3, mp: 0.4, l: 0.6, g: 9.81},
        )
        assert model.coordinate_names == ("x", "theta")
        assert model.input_names == ("F",)
        assert model.param_names == ("mc", "mp", "l", "g")
        _compare(model, cart_pendulum_casadi())

    def test_kane_torsional_matches_casadi_model(self):
        kane, (phi1, _phi2, w1, _w2, T), (I1, I2, k, d) = _kane_torsional()
        model = MultibodyModel.from_kane(
            kane, [T], [w1], params=[(I1, 0.136), (I2, 0.12), (k, 33.6), (d, 0.016)]
        )
        assert model.coordinate_names == ("phi1", "phi2")
        _compare(model, torsional_oscillator())
        # q'(t) in an output is read as the velocity
        model_qd = MultibodyModel.from_kane(
            kane, [T], [phi1.diff(me.dynamicsymbols._t)],
            params=[(I1, 0.136), (I2, 0.12), (k, 33.6), (d, 0.016)],
        )
        _compare(model_qd, torsional_oscillator())
        assert model.relative_degree() == (1,)

    def test_system_cart_pendulum_matches_casadi_model(self):
        t = me.dynamicsymbols._t
        x, th, xd, thd, F = me.dynamicsymbols("x theta xd thetad F")
        mc, mp, l, g = sp.symbols("mc mp l g")
        N = me.ReferenceFrame("N")
        O = me.Point("O")
        O.set_vel(N, 0)
        cart_pt = O.locatenew("C", x * N.x)
        cart_pt.set_vel(N, xd * N.x)
        P = cart_pt.locatenew("P", l * sp.sin(th) * N.x - l * sp.cos(th) * N.y)
        P.set_vel(N, P.pos_from(O).dt(N).subs({x.diff(t): xd, th.diff(t): thd}))
        cart = me.Particle("cart", cart_pt, mc)
        bob = me.Particle("bob", P, mp)
        system = me.System(N, O)
        system.add_bodies(cart, bob)
        system.q_ind = [x, th]
        system.u_ind = [xd, thd]
        system.kdes = [x.diff(t) - xd, th.diff(t) - thd]
        system.add_loads((cart_pt, F * N.x), (P, -mp * g * N.y))
        system.form_eoms()
        model = MultibodyModel.from_kane(
            system, [F], [x + l * sp.sin(th)], params={mc: 1.3, mp: 0.4, l: 0.6, g: 9.81}
        )
        _compare(model, cart_pendulum_casadi())

    def test_kane_errors(self):
        t = me.dynamicsymbols._t
        q1, u1, T = me.dynamicsymbols("q1 u1 T")
        m = sp.Symbol("m")
        N = me.ReferenceFrame("N")
        O = me.Point("O")
        O.set_vel(N, 0)
        P = O.locatenew("P", q1 * N.x)
        P.set_vel(N, 2 * u1 * N.x)
        kane = me.KanesMethod(N, q_ind=[q1], u_ind=[u1], kd_eqs=[q1.diff(t) - 2 * u1])
        kane.kanes_equations([me.Particle("p", P, m)], [(P, T * N.x)])
        with pytest.raises(ModelError, match="kinematic differential equations must be q' = u"):
            MultibodyModel.from_kane(kane, [T], [q1], params={m: 1.0})
        P2 = O.locatenew("P2", q1 * N.x)
        P2.set_vel(N, u1 * N.x)
        kane2 = me.KanesMethod(N, q_ind=[q1], u_ind=[u1], kd_eqs=[q1.diff(t) - u1])
        kane2.kanes_equations([me.Particle("p", P2, m)], [(P2, T**2 * N.x)])
        with pytest.raises(ModelError, match="affine in the inputs"):
            MultibodyModel.from_kane(kane2, [T], [q1], params={m: 1.0})
        with pytest.raises(ModelError, match="KanesMethod or a System"):
            MultibodyModel.from_kane(object(), [T], [q1])
        # an undeclared parameter is named
        kane3 = me.KanesMethod(N, q_ind=[q1], u_ind=[u1], kd_eqs=[q1.diff(t) - u1])
        kane3.kanes_equations([me.Particle("p", P2, m)], [(P2, T * N.x)])
        with pytest.raises(ModelError, match="M: unknown symbol 'm'"):
            MultibodyModel.from_kane(kane3, [T], [q1])

    def test_dynamicsymbols_with_derivative_velocities(self):
        t = me.dynamicsymbols._t
        th = me.dynamicsymbols("theta")
        m, l, g, c, tau = sp.symbols("m l g c tau")
        thd = th.diff(t)
        model = MultibodyModel.from_sympy(
            [th], [thd], [tau], [[m * l**2]], [-m * g * l * sp.sin(th) - c * thd], [[1]], [th],
            params={m: 0.7, l: 0.4, g: 9.81, c: 0.3},
        )
        assert model.coordinate_names == ("theta",)
        _compare(model, pendulum())

    def test_from_sympy_errors(self):
        x, xd, F, c = sp.symbols("x x_dot F c")
        with pytest.raises(ModelError, match="f: unknown symbol 'c'"):
            MultibodyModel.from_sympy([x], [xd], [F], sp.Matrix([[1]]), [-c * x], [[1]], [x])
        with pytest.raises(ModelError, match="M may depend on q"):
            MultibodyModel.from_sympy(
                [x], [xd], [F], sp.Matrix([[1 + xd**2]]), [0], [[1]], [x]
            )
        with pytest.raises(ModelError, match=r"params\[0\] must be a pair"):
            MultibodyModel.from_sympy([x], [xd], [F], [[1]], [0], [[1]], [x], params=[c])
        with pytest.raises(ModelError, match=r"v must have shape \(1, 1\)"):
            MultibodyModel.from_sympy([x], [xd, c], [F], [[1]], [0], [[1]], [x])


class TestFromSympyNames:
    """Issue 20: string parameter keys, symbols with assumptions, output names."""

    def _chain(self, **assumptions):
        p1, p2, w1, w2, T = sp.symbols("phi1 phi2 w1 w2 T")
        J1, J2, k, lam = sp.symbols("J1 J2 k lambda", **assumptions)
        M = sp.diag(J1, J2)
        f = [-k * (p1 - p2), k * (p1 - p2)]
        return (p1, p2, w1, w2, T), M, f, (J1, J2, k, lam)

    def test_string_keys_match_symbols_with_assumptions(self):
        (p1, p2, w1, w2, T), M, f, _ = self._chain(positive=True)
        model = MultibodyModel.from_sympy(
            [p1, p2], [w1, w2], [T], M, f, [[1], [0]], [w2],
            params={"J1": 0.1, "J2": 0.05, "k": 20.0},
        )
        assert model.param_names == ("J1", "J2", "k")
        np.testing.assert_array_equal(model.p_default, [0.1, 0.05, 20.0])
        Mq = np.asarray(model.functions["M"]([0, 0], model.p_default))
        np.testing.assert_array_equal(np.diag(Mq), [0.1, 0.05])
        # a sympy key without the assumptions of the expressions' symbol is matched by name
        plain = MultibodyModel.from_sympy(
            [p1, p2], [w1, w2], [T], M, f, [[1], [0]], [w2],
            params={sp.Symbol("J1"): 0.1, "J2": 0.05, "k": 20.0},
        )
        assert plain.param_names == ("J1", "J2", "k")

    def test_names_sympify_would_misread(self):
        x, xd, F = sp.symbols("x x_dot F")
        I, lam = sp.Symbol("I"), sp.Symbol("lambda")
        model = MultibodyModel.from_sympy(
            [x], [xd], [F], [[I]], [-lam * x], [[1]], [x], params={"I": 2.0, "lambda": 3.0}
        )
        assert model.param_names == ("I", "lambda")

    def test_parameter_errors_are_clear(self):
        (p1, p2, w1, w2, T), M, f, _ = self._chain()
        J1p = sp.Symbol("J1", positive=True)
        M2 = sp.diag(J1p + sp.Symbol("J1"), sp.Symbol("J2"))
        with pytest.raises(ModelError, match="2 different symbols named 'J1'"):
            MultibodyModel.from_sympy(
                [p1, p2], [w1, w2], [T], M2, f, [[1], [0]], [w2],
                params={"J1": 1.0, "J2": 1.0, "k": 1.0},
            )
        with pytest.raises(ModelError, match="parameter J1: value must be a number"):
            MultibodyModel.from_sympy(
                [p1, p2], [w1, w2], [T], M, f, [[1], [0]], [w2],
                params={"J1": "heavy", "J2": 1.0, "k": 1.0},
            )
        with pytest.raises(ModelError, match="not a symbol name"):
            MultibodyModel.from_sympy(
                [p1, p2], [w1, w2], [T], M, f, [[1], [0]], [w2], params={"J 1": 1.0}
            )

    def test_output_names_from_expressions(self):
        (p1, p2, w1, w2, T), M, f, _ = self._chain()
        params = {"J1": 0.1, "J2": 0.05, "k": 20.0}
        m1 = MultibodyModel.from_sympy([p1, p2], [w1, w2], [T], M, f, [[1], [0]], [w2], params)
        assert m1.output_names == ("w2",)
        m2 = MultibodyModel.from_sympy(
            [p1, p2], [w1, w2], [T], M, f, [[1], [0]], [p1 - p2], params
        )
        assert m2.output_names == ("phi1 - phi2",)
        m3 = MultibodyModel.from_sympy(
            [p1, p2], [w1, w2], [T], M, f, [[1], [0]], [w2], params, output_names=["speed"]
        )
        assert m3.output_names == ("speed",)
        kane, (_phi1, _phi2, w1k, _w2, Tk), _ = _kane_torsional()
        mk = MultibodyModel.from_kane(
            kane, [Tk], [w1k], params={"I1": 0.136, "I2": 0.12, "k": 33.6, "d": 0.016}
        )
        assert mk.output_names == ("phi1_dot",)
        t = me.dynamicsymbols._t
        mk2 = MultibodyModel.from_kane(
            kane, [Tk], [_phi1.diff(t)], params={"I1": 0.136, "I2": 0.12, "k": 33.6, "d": 0.016}
        )
        assert mk2.output_names == ("phi1_dot",)
