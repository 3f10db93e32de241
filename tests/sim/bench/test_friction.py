"""Stick-slip friction: exact sticking, breakaway, analytic slip, the torsional bench."""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.core.kernels import compile_functions
from servofunnel.core.model import MultibodyModel
from servofunnel.core.systems import torsional_oscillator
from servofunnel.sim.bench import BenchError, CoulombFriction, Plant

I_FLY = 0.2


def flywheel() -> MultibodyModel:
    """A single flywheel ``I phi'' = u`` (parameter ``I``)."""
    q, v, u, inertia = ca.SX.sym("phi", 1), ca.SX.sym("phi_dot", 1), ca.SX.sym("u"), ca.SX.sym("I")
    return MultibodyModel(
        q, v, u, inertia, ca.SX(0), 1.0, v[0], params=[(inertia, I_FLY)], coordinate_names=["phi"]
    )


FLY = flywheel()
TORS = torsional_oscillator()


def run(block, x0, torques, p=None):
    """States at every sample (row 0 = x0) and logs, for rows of substep torques."""
    K = compile_functions([block.fn]).kernel(block.name)
    p = block.p if p is None else p
    x = np.array(x0, dtype=float)
    xs, logs = [x], []
    for row in torques:
        xn, _, lg = K(0.0, x, np.atleast_1d(row), np.zeros(0), p)
        x = np.array(xn, dtype=float).reshape(-1)
        assert x.size == block.n_x  # the state keeps its layout
        xs.append(x)
        logs.append(np.array(lg, dtype=float).reshape(-1))
    return np.array(xs), np.array(logs)


def ramp_torques(rate, ns, n_samples, slope, offset=0.0):
    """Substep torques = exact mean of ``offset + slope * t`` over each substep."""
    h = 1.0 / (rate * ns)
    mid = (np.arange(n_samples * ns) + 0.5) * h
    return (offset + slope * mid).reshape(n_samples, ns)


@pytest.mark.parametrize(
    "torque",
    [
        lambda t: np.full_like(t, 2.4),
        lambda t: np.full_like(t, -2.4),
        lambda t: 2.49 * np.sin(2 * np.pi * 3.0 * t),
    ],
    ids=["constant", "negative", "sine"],
)
def test_flywheel_at_rest_stays_exactly_at_rest(torque):
    dt, ns = 1e-3, 4
    plant = Plant(FLY, friction=[CoulombFriction(0, Fc=2.0, Fs=2.5, vs=0.02)], substeps=ns)
    t = (np.arange(3000 * ns) + 0.5) * dt / ns
    tq = torque(t).reshape(-1, ns)
    x0 = plant.x0([0.123456789], [0.0])
    xs, logs = run(plant.sample_block(dt), x0, tq)
    assert np.all(xs == x0)  # q, v and stuck flag unchanged, to the bit
    # friction is the constraint force: exactly opposite to the applied torque
    np.testing.assert_allclose(logs[:, 0], -tq.mean(axis=1), rtol=0, atol=1e-14)


def test_breakaway_on_a_ramp_matches_the_crossing_time():
    """Fs = Fc: after breakaway v(t) = r/(2I) (t - t*)^2 with t* = Fs / r."""
    rate, ns, r, F = 1000.0, 4, 0.7, 1.3
    h = 1.0 / (rate * ns)
    t_star = F / r
    plant = Plant(FLY, friction=[CoulombFriction(0, Fc=F)], substeps=ns)
    xs, _ = run(
        plant.sample_block(1 / rate), plant.x0([0.0], [0.0]), ramp_torques(rate, ns, 3000, r)
    )
    t = np.arange(xs.shape[0]) / rate
    v = xs[:, 1]
    assert np.all(v[t <= t_star - h] == 0.0)
    assert np.all(xs[t <= t_star - h, 0] == 0.0)
    assert np.all(v[t >= t_star + h] > 0.0)
    after = t > t_star + 0.1
    t_est = t[after] - np.sqrt(2 * I_FLY * v[after] / r)
    assert np.max(np.abs(t_est - t_star)) < h


def test_breakaway_happens_at_the_static_level_not_the_coulomb_level():
    rate, ns, r = 1000.0, 4, 1.0
    h = 1.0 / (rate * ns)
    Fc, Fs = 1.0, 1.5
    plant = Plant(FLY, friction=[CoulombFriction(0, Fc=Fc, Fs=Fs, vs=0.05)], substeps=ns)
    xs, logs = run(
        plant.sample_block(1 / rate), plant.x0([0.0], [0.0]), ramp_torques(rate, ns, 2500, r)
    )
    t = np.arange(xs.shape[0]) / rate
    stuck = t <= Fs / r - h
    assert np.all(xs[stuck, 1] == 0.0) and np.all(xs[stuck, 2] == 1.0)
    assert np.all(xs[t >= Fs / r + h, 1] > 0.0) and np.all(xs[t >= Fs / r + h, 2] == 0.0)
    # while slipping, the friction lies between the Coulomb and the static level
    slip = logs[t[:-1] >= Fs / r + h, 0]
    assert np.all((slip <= -Fc) & (slip >= -Fs))


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_slip_deceleration_is_linear_and_stops_at_the_analytic_time(sign):
    """Spin-up (4 N m, 0.5 s) then 0.8 N m < Fc = 2 N m: v = 5 - 6 (t - 0.5), stop at 4/3 s."""
    rate, ns, Fc = 1000.0, 4, 2.0
    plant = Plant(FLY, friction=[CoulombFriction(0, Fc=Fc)], substeps=ns)
    n_up, n_total = 500, 4000
    tq = np.full((n_total, ns), 0.8)
    tq[:n_up] = 4.0
    xs, logs = run(plant.sample_block(1 / rate), plant.x0([0.0], [0.0]), sign * tq)
    t = np.arange(n_total + 1) / rate
    q, v = sign * xs[:, 0], sign * xs[:, 1]
    a_up, a_down = (4.0 - Fc) / I_FLY, (Fc - 0.8) / I_FLY
    t_stop = 0.5 + 5.0 / a_down
    up = t <= 0.5
    np.testing.assert_allclose(v[up], a_up * t[up], rtol=0, atol=1e-12)
    down = (t > 0.5) & (t < t_stop)
    np.testing.assert_allclose(v[down], 5.0 - a_down * (t[down] - 0.5), rtol=0, atol=1e-12)
    rest = t >= t_stop
    assert np.all(xs[rest, 1] == 0.0) and np.all(xs[rest, 2] == 1.0)  # exactly 0, no chattering
    assert np.all(xs[rest, 0] == xs[-1, 0])  # position frozen to the bit
    first_zero = t[(t > 0.5) & (v == 0.0)][0]
    assert 0.0 <= first_zero - t_stop < 1.0 / rate
    # the crossing is located inside the substep: the stop position is the analytic one
    q_stop = 0.5 * a_up * 0.5**2 + 5.0**2 / (2 * a_down)
    assert abs(q[-1] - q_stop) < 1e-12
    # friction: -Fc while slipping, exactly the holding force afterwards
    np.testing.assert_allclose(sign * logs[(t[:-1] > 0.0) & (t[1:] < t_stop), 0], -Fc, atol=1e-12)
    np.testing.assert_allclose(sign * logs[t[:-1] > t_stop, 0], -0.8, atol=1e-12)


def test_reversal_inside_a_substep_is_resolved():
    """v0 = 2.0123, torque -3 N m > Fs: stop at v0/25 s, then slip backwards with -5 rad/s^2."""
    rate, ns, F, v0 = 1000.0, 4, 2.0, 2.0123
    plant = Plant(FLY, friction=[CoulombFriction(0, Fc=F)], substeps=ns)
    xs, _ = run(plant.sample_block(1 / rate), plant.x0([0.0], [v0]), np.full((200, ns), -3.0))
    t = np.arange(201) / rate
    t_c = v0 / 25.0  # between two substep instants
    v_exact = np.where(t < t_c, v0 - 25.0 * t, -5.0 * (t - t_c))
    q_exact = np.where(t < t_c, v0 * t - 12.5 * t**2, v0**2 / 50.0 - 2.5 * (t - t_c) ** 2)
    np.testing.assert_allclose(xs[:, 1], v_exact, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xs[:, 0], q_exact, rtol=0, atol=1e-12)
    assert np.all(xs[1:, 2] == 0.0)  # slipping throughout (the stop is inside a substep)


def test_torsional_phi1_stuck_phi2_rings_like_a_one_dof_oscillator():
    """k |phi2(0)| < Fs: phi1 never moves; phi2 obeys I2 phi2'' = -k phi2 - d phi2'."""
    rate = 1000.0
    _, I2, k, d = TORS.p_default
    plant = Plant(TORS, friction=[CoulombFriction("phi1", Fc=2.0)])
    x0 = plant.x0([0.0, 0.05], [0.0, 0.1])  # spring torque <= k*0.05 + d*0.1 = 1.68 N m
    xs, logs = run(plant.sample_block(1 / rate), x0, np.zeros((2000, 4)))
    assert np.all(xs[:, 0] == 0.0) and np.all(xs[:, 2] == 0.0) and np.all(xs[:, 4] == 1.0)
    Phi = sla.expm(np.array([[0.0, 1.0], [-k / I2, -d / I2]]) / rate)
    z = np.array([0.05, 0.1])
    ref = [z]
    for _ in range(2000):
        z = Phi @ z
        ref.append(z)
    np.testing.assert_allclose(xs[:, [1, 3]], np.array(ref), rtol=0, atol=1e-10)
    # friction = the holding torque: momentum balance I2 dv2 = F dt (phi1 fixed)
    np.testing.assert_allclose(I2 * np.diff(xs[:, 3]), logs[:, 0] / rate, rtol=0, atol=1e-14)


def test_torsional_twist_above_breakaway_comes_to_rest_without_chattering():
    rate = 1000.0
    plant = Plant(TORS, friction=[CoulombFriction("phi1", Fc=2.0)])
    k = TORS.p_default[2]
    xs, logs = run(
        plant.sample_block(1 / rate), plant.x0([0.0, 0.3], [0.0, 0.0]), np.zeros((5000, 4))
    )
    stuck = xs[:, 4]
    assert np.array_equal(stuck == 1.0, xs[:, 2] == 0.0)  # flag <=> v1 exactly 0
    transitions = np.count_nonzero(np.diff(stuck))
    last_slip = np.nonzero(stuck == 0.0)[0].max()
    assert transitions < 20  # a handful of stick-slip cycles, not chattering
    assert last_slip < 4000  # at rest (stuck) for the last second ...
    tail = slice(last_slip + 1, None)
    assert np.all(xs[tail, 0] == xs[-1, 0])  # ... to the bit, while phi2 keeps ringing
    assert np.max(np.abs(k * (xs[tail, 0] - xs[tail, 1]))) < 2.0
    # holding force <= Fs, up to the load change within one substep (breakaway is
    # decided at substep starts): load rate k |v2 - v1| times h = 0.25 ms
    h = 1e-3 / 4
    assert np.max(np.abs(logs)) <= 2.0 + k * np.max(np.abs(xs[:, 3] - xs[:, 2])) * h


@functools.cache
def _torsional_block():
    plant = Plant(TORS, friction=[CoulombFriction("phi1", Fc=1.0)])
    return plant.sample_block(1e-3), plant


@settings(max_examples=25, deadline=None)
@given(
    twist=st.floats(-0.3, 0.3),
    v1=st.floats(-3.0, 3.0),
    v2=st.floats(-3.0, 3.0),
    Fc=st.floats(0.0, 3.0),
    extra=st.floats(0.0, 1.0),
    viscous=st.floats(0.0, 0.05),
    torque=st.floats(-4.0, 4.0),
)
def test_torsional_friction_properties(twist, v1, v2, Fc, extra, viscous, torque):
    """Momentum balance, friction bounded by Fs (+ viscous), stuck <=> v1 = 0, dissipation."""
    rate = 1000.0
    I1, I2, k, _ = TORS.p_default
    Fs = Fc + extra
    block, plant = _torsional_block()  # one kernel for every example: friction enters via p
    p = block.p.copy()  # model parameters, friction, derived entries (M^-1, 1/G), dt
    p[4:8] = [Fc, Fs, 0.05, viscous]
    xs, logs = run(block, plant.x0([0.0, twist], [v1, v2]), np.full((400, 4), torque), p=p)
    F = logs[:, 0]
    dp = I1 * np.diff(xs[:, 2]) + I2 * np.diff(xs[:, 3])
    np.testing.assert_allclose(dp, (torque + F) / rate, rtol=0, atol=1e-13)
    vmax = np.max(np.abs(xs[:, 2]))
    load_step = k * np.max(np.abs(xs[:, 3] - xs[:, 2])) / rate / 4  # load change per substep
    assert np.all(np.abs(F) <= Fs + viscous * vmax + load_step + 1e-5)
    assert np.array_equal(xs[:, 4] == 1.0, xs[:, 2] == 0.0)
    if torque == 0.0:
        E = (
            0.5 * I1 * xs[:, 2] ** 2
            + 0.5 * I2 * xs[:, 3] ** 2
            + 0.5 * k * (xs[:, 0] - xs[:, 1]) ** 2
        )
        assert np.all(np.diff(E) <= 1e-9 * (1.0 + E[0]))


def test_friction_parameters_vary_without_rebuilding():
    """One block, Fc changed through p: the deceleration follows the new level."""
    plant = Plant(FLY, friction=[CoulombFriction(0, Fc=1.0)])
    block = plant.sample_block(1e-3)
    K = compile_functions([block.fn]).kernel(block.name)
    p = block.p.copy()
    p[1:3] = 0.5  # Fc = Fs = 0.5
    x, _, lg = K(0.0, plant.x0([0.0], [1.0]), np.zeros(4), np.zeros(0), p)
    assert x[1] == pytest.approx(1.0 - 0.5 / I_FLY * 1e-3, abs=1e-14)
    assert lg[0] == pytest.approx(-0.5, abs=1e-14)


def test_coulomb_friction_validation():
    with pytest.raises(BenchError, match=r"Fc must be finite and >= 0"):
        CoulombFriction(0, Fc=-1.0)
    with pytest.raises(BenchError, match=r"Fs must be >= Fc"):
        CoulombFriction(0, Fc=2.0, Fs=1.0)
    with pytest.raises(BenchError, match=r"vs must be finite and > 0"):
        CoulombFriction(0, Fc=1.0, vs=0.0)
    with pytest.raises(BenchError, match=r"viscous must be finite and >= 0"):
        CoulombFriction(0, Fc=1.0, viscous=-0.1)
    with pytest.raises(BenchError, match="index or a coordinate name"):
        CoulombFriction(1.5, Fc=1.0)
    fr = CoulombFriction("phi1", Fc=1.0)
    assert fr.Fs == 1.0 and np.array_equal(fr.params(), [1.0, 1.0, 0.01, 0.0])
    assert CoulombFriction.slip_force(0.0, 1.0, [1.0, 1.5, 0.1, 0.0]) == pytest.approx(-1.5)
    assert float(CoulombFriction.slip_force(-1.0, -1.0, [1.0, 1.5, 0.1, 0.2])) == pytest.approx(
        1.0 + 0.5 * np.exp(-100.0) + 0.2
    )
