"""Non-minimum-phase examples (issue 15): the relocated-output oscillator and the arm.

Independent references: the zero dynamics of the relocated output in closed form (roots of
``I2 (1 - lam) s^2 + d s + k``) against the normal form; the arm's equations against energy
conservation; its stable inverse against a fine RK4 simulation of the model.
"""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core.feedforward import ServoConstraintFeedforward, UnstableZeroDynamics
from servofunnel.core.feedforward.stable_inversion import StableInversionFeedforward
from servofunnel.core.model import ModelError
from servofunnel.core.normal_form import byrnes_isidori
from servofunnel.core.reference import PolynomialTransition
from servofunnel.core.systems import (
    ARM_NOMINAL,
    TORSIONAL_NOMINAL,
    arm_tip_angle,
    passive_joint_arm,
    torsional_relocated,
)


def _closed_form(lam: float) -> np.ndarray:
    I2, k, d = TORSIONAL_NOMINAL["I2"], TORSIONAL_NOMINAL["k"], TORSIONAL_NOMINAL["d"]
    return np.sort_complex(np.append(np.roots([I2 * (1 - lam), d, k]), 0.0))


@pytest.mark.parametrize("lam", [-0.5, 0.0, 0.5, 0.9, 1.1, 2.0, 3.0])
def test_relocated_output_zero_dynamics_match_the_closed_form(lam):
    nf = byrnes_isidori(torsional_relocated(lam).linearize())
    ev = np.sort_complex(nf.zero_dynamics_eigenvalues)
    np.testing.assert_allclose(ev, _closed_form(lam), rtol=1e-8, atol=1e-8)
    # minimum phase (apart from the rigid rotation) for lam < 1, non-minimum phase above
    expected = "minimum phase" if lam < 1 else "non-minimum phase"
    assert nf.reduced_minimum_phase == expected
    assert (nf.minimum_phase == "non-minimum phase") == (lam > 1)


def test_relocated_output_arguments():
    with pytest.raises(ModelError, match="lam must be a finite number != 1"):
        torsional_relocated(1.0)
    with pytest.raises(ModelError, match="lam"):
        torsional_relocated(float("nan"))
    with pytest.raises(ModelError, match="I2 must be finite and > 0"):
        torsional_relocated(2.0, I2=0.0)


def _rk4(model, x, u, h, steps):
    ode, p = model.functions["ode"], model.p_default

    def f(x):
        return np.asarray(ode(x, u, p), dtype=float).reshape(-1)

    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_arm_conserves_energy_without_damping_and_input():
    model = passive_joint_arm(d=0.0)
    P = dict(ARM_NOMINAL)

    def energy(x):
        q2, v = x[1], x[2:]
        c2 = np.cos(q2)
        m12 = P["m2"] * (P["l2"] ** 2 / 3 + P["l1"] * P["l2"] * c2 / 2)
        M = np.array([
            [P["J1"] + P["m1"] * P["l1"] ** 2 / 3
             + P["m2"] * (P["l1"] ** 2 + P["l2"] ** 2 / 3 + P["l1"] * P["l2"] * c2), m12],
            [m12, P["m2"] * P["l2"] ** 2 / 3],
        ])  # fmt: skip
        return 0.5 * v @ M @ v + 0.5 * P["k"] * q2**2

    x = np.array([0.3, 0.8, 2.0, -3.0])  # large motion: the Coriolis terms matter
    E0 = energy(x)
    for _ in range(20):
        x = _rk4(model, x, np.zeros(1), 1e-4, 100)
        assert energy(x) == pytest.approx(E0, rel=1e-8)
    assert abs(x[1] - 0.8) > 0.1  # it moved


def test_arm_is_non_minimum_phase_and_the_forward_scheme_is_refused():
    model = passive_joint_arm()
    nf = byrnes_isidori(model.linearize())
    assert nf.minimum_phase == "non-minimum phase"
    unstable = nf.zero_dynamics_eigenvalues[nf.zero_dynamics_eigenvalues.real > 0]
    ref = PolynomialTransition(0.0, 1.0, 0.0, 1.5)
    with pytest.raises(UnstableZeroDynamics, match=f"{unstable[0].real:.3f}"):
        ServoConstraintFeedforward(model, ref, 1e-3)
    # the tip angle is the model's output
    q = np.array([0.4, -0.7])
    tip = float(model.functions["h"](q, np.zeros(2), model.p_default))
    assert tip == pytest.approx(float(arm_tip_angle(q[0], q[1], 0.5, 0.5)))
    x, y = 0.5 * np.cos(0.4) + 0.5 * np.cos(-0.3), 0.5 * np.sin(0.4) + 0.5 * np.sin(-0.3)
    assert tip == pytest.approx(np.arctan2(y, x))  # the tip's angle from its position


def test_arm_stable_inverse_tracks_on_the_model_to_the_discretisation_error():
    """The held inverse input, simulated on the nonlinear model by fine RK4, keeps the tip
    on y_ref to O(dt) (the hold of u_{k+1} over [t_k, t_k+1)): the error halves with dt."""
    model = passive_joint_arm()
    ref = PolynomialTransition(0.0, 1.0, 0.0, 1.5)
    errs = []
    for dt in (2e-3, 1e-3):
        si = StableInversionFeedforward(model, ref, dt, t0=0.0, tf=1.5)
        tr = si.solve()
        assert tr.t[0] < -0.3  # pre-actuation: the zero dynamics' 22 1/s give T_pre = 0.36 s
        x = np.concatenate([tr.q[0], tr.v[0]])
        e = []
        for k in range(len(tr.t)):
            e.append(arm_tip_angle(x[0], x[1], 0.5, 0.5) - ref(tr.t[k])[0])
            x = _rk4(model, x, tr.u[k], dt / 4, 4)
        assert np.all(np.isfinite(x))
        errs.append(float(np.max(np.abs(e))))
        assert abs(float(tr.q[:, 1].max())) > 0.1  # the passive joint swings: nonlinear regime
    print(f"arm tip error vs dt: {errs}")  # 1.15e-3, 5.8e-4
    assert errs[1] < 1e-3
    assert errs[0] / errs[1] == pytest.approx(2.0, rel=0.05)
