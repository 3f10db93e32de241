"""A constant mass matrix: M^-1 and 1/G are derived parameters, the loop multiplies.

References: the closed-form inverse of a 2x2 mass matrix, and the same plant with the
solves kept in the loop (``hoist=False``, the arithmetic of the earlier versions).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from servofunnel.core.kernels import compile_functions
from servofunnel.core.model import MultibodyModel
from servofunnel.core.systems import torsional_oscillator
from servofunnel.core.systems.crane import cart_pendulum_crane
from servofunnel.sim.bench import BenchError, CoulombFriction, Plant


def coupled(a: float = 2.0, b: float = 1.0, c: float = 0.6, k: float = 40.0) -> MultibodyModel:
    """Two coordinates, constant dense mass matrix ``[[a, c], [c, b]]``, springs to ground."""
    q, v, u = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("u")
    pa, pb, pc, pk = (ca.SX.sym(s) for s in ("a", "b", "c", "k"))
    M = ca.blockcat([[pa, pc], [pc, pb]])
    f = -pk * q - 0.05 * v + ca.vertcat(0.0, -0.3 * pk * (q[1] - q[0]))
    return MultibodyModel(
        q, v, u, M, f, ca.DM([1.0, 0.0]), q[1],
        params=[(pa, a), (pb, b), (pc, c), (pk, k)], name="coupled",
    )  # fmt: skip


def _run(block, x0, torques):
    K = compile_functions([block.fn]).kernel(block.name)
    x, xs, logs = np.array(x0, dtype=float), [], []
    for row in torques:
        x, _, lg = K(0.0, x, row, np.zeros(0), block.p)
        x = np.array(x, dtype=float).reshape(-1)  # a copy: the kernel reuses its outputs
        xs.append(x)
        logs.append(np.array(lg, dtype=float).reshape(-1))
    return np.array(xs), np.array(logs)


def _divisions(fn: ca.Function) -> int:
    f = fn if fn.is_a("SXFunction") else fn.expand()
    return sum(f.instruction_id(k) == ca.OP_DIV for k in range(f.n_instructions()))


def test_derived_entries_are_the_closed_form_inverse():
    a, b, c = 2.5, 1.2, 0.7
    model = coupled()
    p = model.params(a=a, b=b, c=c)
    det = a * b - c * c
    Minv = np.array([[b, -c], [-c, a]]) / det
    plant = Plant(model, p=p)
    assert plant.constant_mass and plant.hoisted and plant.n_derived == 4
    np.testing.assert_allclose(plant.derived(), Minv.ravel(order="F"), rtol=1e-15)
    fr = Plant(model, p=p, friction=[CoulombFriction(0, Fc=1.0)])
    # then 1/G, G = E^T M^-1 E = (M^-1)_00 = b / det
    np.testing.assert_allclose(fr.derived(), [*Minv.ravel(order="F"), det / b], rtol=1e-15)
    blk = fr.sample_block(1e-3)
    assert np.array_equal(blk.p, [*p, *fr.friction[0].params(), *fr.derived(), 1e-3])
    # two elements: G = M^-1; stuck sets {0}, {1}, {0, 1}: 1/G_00, 1/G_11, G^-1 = M
    two = Plant(model, p=p, friction=[CoulombFriction(0, Fc=1.0), CoulombFriction(1, Fc=1.0)])
    expect = [*Minv.ravel(order="F"), 1 / Minv[0, 0], 1 / Minv[1, 1], a, c, c, b]
    np.testing.assert_allclose(two.derived(), expect, rtol=1e-14)
    # without hoisting, and for a q-dependent mass matrix, there are no derived entries
    assert Plant(model, p=p, hoist=False).sample_block(1e-3).p.size == 4 + 1
    crane = Plant(cart_pendulum_crane())
    assert not crane.constant_mass and not crane.hoisted and crane.n_derived == 0
    assert np.array_equal(crane.sample_block(1e-3).p, [*crane.p, 1e-3])


def test_hoisted_map_has_no_parameter_divisions():
    """The frictionless map divides only for ``h = dt / substeps``; the solves divided."""
    for model in (torsional_oscillator(), coupled()):
        hoisted = Plant(model).sample_block(1e-3).fn
        solved = Plant(model, hoist=False).sample_block(1e-3).fn
        assert _divisions(hoisted) == 1
        assert _divisions(solved) >= 4 * 4  # at least one per stage and substep
    # a q-dependent mass matrix keeps its solves
    assert _divisions(Plant(cart_pendulum_crane()).sample_block(1e-3).fn) >= 16


@pytest.mark.parametrize(
    "friction",
    [
        (),
        (CoulombFriction(0, Fc=0.8, Fs=1.1),),
        (CoulombFriction(0, Fc=0.8, Fs=1.1), CoulombFriction(1, Fc=0.3, viscous=0.01)),
    ],
)
def test_hoisted_map_equals_the_solves_to_rounding(friction):
    """Same trajectory (stick-slip included) as the solves in the loop, to rounding."""
    model = coupled()
    p = model.params(a=2.5, b=1.2, c=0.7)  # not the defaults: derived from the true values
    rng = np.random.default_rng(4)
    t = np.arange(3000) * 1e-3
    tau = 1.6 * np.sin(2 * np.pi * 0.7 * t) + rng.uniform(-0.2, 0.2, t.size)  # slow reversals
    torques = np.repeat(tau[:, None], 4, axis=1)
    runs = []
    for hoist in (True, False):
        plant = Plant(model, p=p, friction=friction, hoist=hoist)
        runs.append(_run(plant.sample_block(1e-3), plant.x0([0.02, -0.01], [0.0, 0.0]), torques))
    (xa, la), (xb, lb) = runs
    assert np.max(np.abs(xa[:, :4] - xb[:, :4])) < 1e-11 * (1.0 + np.max(np.abs(xb[:, :4])))
    np.testing.assert_allclose(la, lb, rtol=0, atol=1e-9)
    for j in range(len(friction)):  # the run exercises sticking and slipping
        assert np.array_equal(xa[:, 4 + j], xb[:, 4 + j])
        assert 0.05 < np.mean(xa[:, 4 + j]) < 0.95


def test_derived_entries_follow_the_true_parameters():
    """A second plant with other true inertias: its own derived entries, the same map."""
    model = torsional_oscillator()
    p1, p2 = model.p_default, model.params(I1=0.2, I2=0.05)
    b1, b2 = Plant(model, p=p1).sample_block(5e-4), Plant(model, p=p2).sample_block(5e-4)
    assert b1.fn is b2.fn
    assert np.array_equal(b2.p[4:6], [1.0 / 0.2, 1.0 / 0.05])


def test_singular_mass_matrix_is_refused():
    plant = Plant(coupled())
    plant.p = plant.model.params(a=1.0, b=1.0, c=1.0)  # det 0 (past the constructor's check)
    with pytest.raises(BenchError, match=r"M\^-1 .* not finite"):
        plant.block_parameters(1e-3)
