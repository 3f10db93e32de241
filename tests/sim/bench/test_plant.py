"""Plant integration without friction: exact zero-order-hold reference, orders, contracts."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.core.kernels import compile_functions
from servofunnel.core.systems import torsional_oscillator
from servofunnel.sim.bench import (
    METHODS,
    RK4,
    BenchError,
    ButcherTable,
    CoulombFriction,
    Plant,
    butcher_table,
)

MODEL = torsional_oscillator()


def _kernel(block):
    return compile_functions([block.fn]).kernel(block.name)


def simulate(block, x0, torques):
    """Run a plant block over rows of ``torques`` (one row = the substep torques)."""
    K = _kernel(block)
    xs = [np.array(x0, dtype=float)]
    logs = []
    x = xs[0]
    w = np.zeros(0)
    for row in torques:
        xn, _, lg = K(0.0, x, np.atleast_1d(row), w, block.p)
        x = np.array(xn, dtype=float).reshape(-1)
        assert x.size == block.n_x  # the state keeps its layout
        xs.append(x)
        logs.append(np.array(lg, dtype=float).reshape(-1))
    return np.array(xs), np.array(logs)


def linear_torsional(p):
    """Continuous (A, B) of the full 4-state torsional oscillator, written out by hand."""
    I1, I2, k, d = p
    Mi = np.diag([1.0 / I1, 1.0 / I2])
    K = np.array([[k, -k], [-k, k]])
    D = np.array([[d, -d], [-d, d]])
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-Mi @ K, -Mi @ D]])
    B = np.concatenate([np.zeros(2), Mi @ np.array([1.0, 0.0])])
    return A, B


def exact_zoh(p, x0, torques, h):
    """Exact solution for torques held over consecutive intervals of length h."""
    A, B = linear_torsional(p)
    aug = np.zeros((5, 5))
    aug[:4, :4] = A
    aug[:4, 4] = B
    Phi = sla.expm(aug * h)
    x = np.array(x0, dtype=float)
    out = [x]
    for u in torques:
        x = Phi[:4, :4] @ x + Phi[:4, 4] * u
        out.append(x)
    return np.array(out)


X0 = np.array([0.05, -0.05, 0.1, 0.0])


def _random_inputs(rate, duration, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, round(duration * rate))


@pytest.mark.parametrize(("rate", "tol"), [(1000.0, 2e-9), (2000.0, 2e-10)])
def test_rk4_matches_exact_zoh_at_sample_instants(rate, tol):
    dt = 1.0 / rate
    plant = Plant(MODEL)  # rk4, 4 substeps
    u = _random_inputs(rate, 2.0, 1)
    xs, logs = simulate(
        plant.sample_block(dt), plant.x0(X0[:2], X0[2:]), np.repeat(u[:, None], 4, 1)
    )
    ref = exact_zoh(MODEL.p_default, X0, u, dt)
    err = np.max(np.abs(xs - ref))
    assert err < tol, err
    assert logs.shape == (u.size, 0)


def test_substep_torques_are_held_per_substep():
    """Different torques on each substep: exact reference on the substep grid."""
    dt, ns = 1e-3, 4
    plant = Plant(MODEL, substeps=ns)
    rng = np.random.default_rng(7)
    tq = rng.uniform(-2.0, 2.0, (500, ns))
    xs, _ = simulate(plant.sample_block(dt), plant.x0(X0[:2], X0[2:]), tq)
    ref = exact_zoh(MODEL.p_default, X0, tq.reshape(-1), dt / ns)[::ns]
    assert np.max(np.abs(xs - ref)) < 1e-9


def test_true_parameters_enter_through_p():
    """A perturbed true plant (one kernel, other numbers) still matches its exact solution."""
    dt = 5e-4
    p_true = MODEL.params(I1=0.15, k=30.0, d=0.05)
    plant = Plant(MODEL, p=p_true)
    block = plant.sample_block(dt)
    I1, I2 = p_true[:2]
    # then the derived M^-1 = diag(1/I1, 1/I2) (constant mass matrix), the period last
    assert np.array_equal(block.p, [*p_true, 1.0 / I1, 1.0 / I2, dt])
    u = _random_inputs(2000.0, 0.5, 3)
    xs, _ = simulate(block, plant.x0(X0[:2], X0[2:]), np.repeat(u[:, None], 4, 1))
    ref = exact_zoh(p_true, X0, u, dt)
    assert np.max(np.abs(xs - ref)) < 1e-10


@pytest.mark.parametrize("method", ["euler", "heun", "rk3", "rk4"])
def test_convergence_order_by_halving_substeps(method):
    dt = 2e-3
    u = _random_inputs(500.0, 1.0, 5)
    ref = exact_zoh(MODEL.p_default, X0, u, dt)
    errs = []
    for ns in (4, 8, 16):
        plant = Plant(MODEL, method=method, substeps=ns)
        xs, _ = simulate(
            plant.sample_block(dt), plant.x0(X0[:2], X0[2:]), np.repeat(u[:, None], ns, 1)
        )
        errs.append(np.max(np.abs(xs - ref)))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    expect = METHODS[method].order
    assert np.all(np.abs(orders - expect) < 0.1), (errs, orders)


def _stability_polynomial(z, order):
    return sum(z**k / math.factorial(k) for k in range(order + 1))


@settings(max_examples=60, deadline=None)
@given(
    z=st.floats(min_value=-3.0, max_value=1.0, allow_nan=False),
    name=st.sampled_from(sorted(METHODS)),
)
def test_tables_reproduce_truncated_exponential_on_linear_ode(z, name):
    """For s = p <= 4 stages, one step on x' = x is the Taylor polynomial of exp(z)."""
    table = METHODS[name]
    assert table.stages == table.order
    x1 = table.step(lambda t, x: x, 0.0, 1.0, z)
    assert x1 == pytest.approx(_stability_polynomial(z, table.order), rel=1e-13, abs=1e-13)


def test_butcher_table_validation():
    with pytest.raises(BenchError, match="strictly lower triangular"):
        ButcherTable("implicit", [[0.5]], [1.0], [0.5], 1)
    with pytest.raises(BenchError, match="row sums"):
        ButcherTable("bad_c", [[0.0, 0.0], [1.0, 0.0]], [0.5, 0.5], [0.0, 0.5], 2)
    with pytest.raises(BenchError, match="order condition"):
        ButcherTable("heun_as_3", [[0.0, 0.0], [1.0, 0.0]], [0.5, 0.5], [0.0, 1.0], 3)
    with pytest.raises(BenchError, match=r"order must be an integer in 1\.\.4"):
        ButcherTable("rk4_as_5", RK4.A, RK4.b, RK4.c, 5)
    with pytest.raises(BenchError, match="shape"):
        ButcherTable("shape", [[0.0]], [0.5, 0.5], [0.0, 0.0], 1)
    with pytest.raises(BenchError, match="method must be one of"):
        butcher_table("rk45")
    assert butcher_table("RK4") is RK4


def test_plant_validation_and_x0():
    with pytest.raises(BenchError, match=r"Plant\.p must have 4 entries"):
        Plant(MODEL, p=[1.0, 2.0])
    with pytest.raises(BenchError, match="substeps must be an integer >= 1"):
        Plant(MODEL, substeps=0)
    with pytest.raises(BenchError, match="at most one element per coordinate"):
        Plant(MODEL, friction=[CoulombFriction(0, 1.0), CoulombFriction("phi1", 2.0)])
    with pytest.raises(BenchError, match="not a coordinate"):
        Plant(MODEL, friction=[CoulombFriction("phi3", 1.0)])
    with pytest.raises(BenchError, match=r"coordinate must be in 0\.\.1"):
        Plant(MODEL, friction=[CoulombFriction(2, 1.0)])
    with pytest.raises(BenchError, match="dt must be finite and > 0"):
        Plant(MODEL).sample_block(0.0)
    plant = Plant(MODEL, friction=[CoulombFriction("phi2", 1.0)])
    assert plant.friction_index == (1,)
    assert np.array_equal(plant.x0([1.0, 2.0], [3.0, 0.0]), [1.0, 2.0, 3.0, 0.0, 1.0])
    assert np.array_equal(plant.x0([1.0, 2.0], [0.0, -1.0]), [1.0, 2.0, 0.0, -1.0, 0.0])
    with pytest.raises(BenchError, match="v0 must have 2 entries"):
        plant.x0([0.0, 0.0], [0.0])
    block = plant.sample_block(1e-3, substeps=3)
    assert (block.n_x, block.n_in, block.n_w, block.n_out) == (5, 3, 0, 0)
    assert block.fn.numel_out(0) == 5
    assert Plant(MODEL).sample_block(1e-3).fn.numel_out(0) == 4
    assert block.log_names == ("friction",)
    assert plant.param_names[4:] == tuple(
        f"friction[phi2].{k}" for k in ("Fc", "Fs", "vs", "viscous")
    )
    I1, I2 = MODEL.p_default[:2]
    derived = [1.0 / I1, 1.0 / I2, 1.0 / (1.0 / I2)]  # M^-1, then 1/G of phi2; then dt
    assert np.array_equal(block.p, [*MODEL.p_default, 1.0, 1.0, 0.01, 0.0, *derived, 1e-3])


def test_torsional_bench_preset_documents_every_value():
    from servofunnel.sim.bench import TORSIONAL_DEFAULTS, EncoderVelocitySensor, torsional_bench

    bench = torsional_bench()
    assert set(bench.description) == set(TORSIONAL_DEFAULTS)
    for name, entry in bench.description.items():
        assert set(entry) == {"value", "unit", "source"}, name
        assert entry["source"] == "paper" or entry["source"].startswith(("inferred: ", "assumed: "))
    for name in ("I1", "I2", "k", "d"):
        assert bench.description[name]["source"] == "paper"
    assert bench.description["gain"]["source"].startswith("inferred: hypothesis")
    assert bench.description["Fc"]["source"].startswith("inferred: hypothesis")
    assert bench.actuator.gain == 12.5 and bench.actuator.delay == 1
    assert bench.plant.friction[0].Fc == 2.0 and bench.plant.friction_index == (0,)
    assert isinstance(bench.sensor, EncoderVelocitySensor)
    np.testing.assert_array_equal(bench.plant.p, MODEL.p_default)

    sensor, actuator, plant = bench.blocks(5e-4, substeps=3)
    assert actuator.n_out == plant.n_in == 3 * bench.model.m
    assert sensor.n_in == 2 * bench.model.n and sensor.n_out == bench.model.n_out
    assert plant.n_x == 5 and np.array_equal(plant.x0, [0, 0, 0, 0, 1])

    other = torsional_bench(Fc=1.0, I1=0.2, sensor="ideal", lag=None)
    assert other.plant.friction[0].Fs == 1.0  # Fs follows an overridden Fc
    assert other.description["Fc"]["source"] == "override"
    assert other.description["Fs"]["source"].startswith("override")
    assert "counts_per_rev" not in other.description
    assert other.plant.p[0] == 0.2 and other.model.p_default[0] == 0.2
    assert torsional_bench(Fc=0.0).plant.friction == ()
    with pytest.raises(BenchError, match="unknown key"):
        torsional_bench(friction=3.0)
    with pytest.raises(BenchError, match="sensor must be 'encoder' or 'ideal'"):
        torsional_bench(sensor="laser")


def test_bench_blocks_compose_into_a_sampled_loop():
    """Sensor -> (constant command) -> actuator -> plant, by hand: delay, breakaway, encoder."""
    from servofunnel.sim.bench import torsional_bench

    bench = torsional_bench(noise_std=0.0, lag=None)
    dt = 1e-3
    blocks = bench.blocks(dt)
    kernels = [_kernel(b) for b in blocks]
    xs = [b.x0.copy() for b in blocks]
    u_cmd = 0.2  # 2.5 N m > Fc = 2 N m: phi1 breaks away when the command arrives
    ys, qv = [], []
    for _ in range(300):
        state = xs[2]
        y_out = kernels[0](0.0, xs[0], state[:4], np.zeros(1), blocks[0].p)
        xs[0] = np.array(y_out[0]).reshape(-1)
        ys.append(float(np.array(y_out[1]).reshape(-1)[0]))
        a_out = kernels[1](0.0, xs[1], [u_cmd], np.zeros(0), blocks[1].p)
        xs[1] = np.array(a_out[0]).reshape(-1)
        torque = np.array(a_out[1]).reshape(-1).copy()
        p_out = kernels[2](0.0, state, torque, np.zeros(0), blocks[2].p)
        xs[2] = np.array(p_out[0]).reshape(-1)
        qv.append(xs[2].copy())
    qv = np.array(qv)
    assert np.all(qv[0, :4] == 0.0)  # delay 1: nothing acts over the first period
    assert qv[1, 2] > 0.0  # ... then the command breaks phi1 away
    # measured velocity follows the true one within encoder resolution + filter lag
    v_true = np.concatenate([[0.0], qv[:-1, 2]])
    assert np.max(np.abs(np.array(ys[100:]) - v_true[100:])) < 0.5
