"""Drive train beyond the paper's model: rotor on a compliant hub, cogging; the preset keys."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.linalg

from servofunnel.sim.bench import BenchError, torsional_bench
from servofunnel.sim.bench.drivetrain import (
    cogging_torque,
    coupling_frequencies,
    drive_train_model,
    hub_parameters,
)
from servofunnel.sim.bench.presets import DRIVE_TRAIN_DEFAULTS, TORSIONAL_DEFAULTS

I1, I2, K, D = 0.136, 0.12, 33.6, 0.016


def _freqs(model) -> list[float]:
    lin = model.linearize()
    w = np.abs(np.linalg.eigvals(np.asarray(lin.A)).imag)
    return sorted({round(x / (2 * math.pi), 9) for x in w if x > 1e-3})


@pytest.mark.parametrize(("r", "hub_hz"), [(0.1, 80.0), (0.3, 200.0), (0.5, 600.0)])
def test_three_mass_natural_frequencies_match_the_closed_form(r, hub_hz):
    kc, _ = hub_parameters(I1, r, hub_hz, 0.0)
    m = drive_train_model(I1, I2, K, 0.0, rotor_fraction=r, hub_stiffness=kc, hub_damping=0.0)
    assert m.coordinate_names == ("phi_m", "phi1", "phi2") and m.n == 3
    f_lo, f_hi = coupling_frequencies(r * I1, (1 - r) * I1, I2, kc, K)
    assert _freqs(m) == pytest.approx([f_lo, f_hi], rel=1e-9)
    # the upper mode is the hub's two-body frequency, shifted little by the soft shaft
    assert f_hi == pytest.approx(hub_hz, rel=0.02)


def test_stiff_hub_tends_to_the_two_mass_model():
    two = drive_train_model(I1, I2, K, D)
    f2 = _freqs(two)[0]
    assert f2 == pytest.approx(math.sqrt(K * (1 / I1 + 1 / I2)) / (2 * math.pi), rel=1e-4)
    # torque-step response of phi1_dot, exact (expm), three-mass vs two-mass, 1 s
    t = np.linspace(0.0, 1.0, 201)

    def step(model) -> np.ndarray:
        lin = model.linearize()
        A, B, C = (np.asarray(x, dtype=float) for x in (lin.A, lin.B, lin.C))
        n = A.shape[0]
        aug = np.zeros((n + 1, n + 1))
        aug[:n, :n], aug[:n, n:] = A, B
        return np.array([(C @ scipy.linalg.expm(aug * s)[:n, n:]).item() for s in t])

    ref = step(two)
    errs = []
    for hub_hz in (50.0, 100.0, 200.0, 400.0):
        kc, dc = hub_parameters(I1, 0.3, hub_hz, 0.05)
        three = drive_train_model(
            I1, I2, K, D, rotor_fraction=0.3, hub_stiffness=kc, hub_damping=dc
        )
        errs.append(float(np.max(np.abs(step(three) - ref))))
    assert errs == sorted(errs, reverse=True)
    # the difference falls like the compliance 1/k_c, i.e. a factor 4 per doubled frequency
    ratios = [a / b for a, b in itertools.pairwise(errs)]
    assert min(ratios) > 2.5
    assert errs[-1] < 0.01 * float(np.max(np.abs(ref)))


def test_rotor_encoder_sees_the_rotor_inertia_at_high_frequency():
    r, hub_hz = 0.25, 150.0
    kc, dc = hub_parameters(I1, r, hub_hz, 0.05)

    def gain(encoder: str, f: float) -> float:
        m = drive_train_model(
            I1, I2, K, D, rotor_fraction=r, hub_stiffness=kc, hub_damping=dc, encoder=encoder
        )
        lin = m.linearize()
        A, B, C = (np.asarray(x, dtype=float) for x in (lin.A, lin.B, lin.C))
        s = 2j * math.pi * f
        return abs((C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B)).item())

    two = drive_train_model(I1, I2, K, D)
    lin = two.linearize()
    A, B, C = (np.asarray(x, dtype=float) for x in (lin.A, lin.B, lin.C))
    for f in (1.0, 10.0):  # below the hub mode: the same plant as the paper's
        g2 = abs((C @ np.linalg.solve(2j * math.pi * f * np.eye(4) - A, B)).item())
        assert gain("rotor", f) == pytest.approx(g2, rel=0.05)
    f = 1000.0  # far above the hub mode: the drive moves the rotor alone
    assert gain("rotor", f) * 2 * math.pi * f * r * I1 == pytest.approx(1.0, rel=0.05)
    assert gain("flywheel", f) < 0.1 * gain("rotor", f)


def test_cogging_torque_period_amplitude_and_zero_mean():
    A, N = 0.3, 48.0
    m = drive_train_model(cog_amplitude=A, cog_periods=N)
    phi = np.linspace(0.0, 2 * math.pi, 4801)
    tq = cogging_torque(m, phi)
    np.testing.assert_allclose(tq, -A * np.sin(N * phi), atol=1e-12)
    assert abs(np.mean(tq[:-1])) < 1e-12  # zero mean over a revolution
    shifted = cogging_torque(m, phi + 2 * math.pi / N)
    np.testing.assert_allclose(shifted, tq, atol=1e-9)  # period 2 pi / N
    assert np.max(np.abs(tq)) == pytest.approx(A, rel=1e-6)


def test_drive_train_validation():
    with pytest.raises(BenchError, match="rotor_fraction"):
        drive_train_model(rotor_fraction=1.0, hub_stiffness=1.0)
    with pytest.raises(BenchError, match="hub_stiffness"):
        drive_train_model(rotor_fraction=0.2, hub_stiffness=0.0)
    with pytest.raises(BenchError, match="encoder 'rotor' needs"):
        drive_train_model(encoder="rotor")
    with pytest.raises(BenchError, match="encoder must be"):
        drive_train_model(encoder="shaft")
    with pytest.raises(BenchError, match="cog_amplitude"):
        drive_train_model(cog_amplitude=-1.0)


def test_documented_preset_is_unchanged_without_the_new_elements():
    b = torsional_bench()
    assert b.model.name == "torsional_oscillator" and b.fastest_mode_hz is None
    assert set(b.description) == set(TORSIONAL_DEFAULTS)
    assert b.actuator.current_loop is None and b.actuator.lag == TORSIONAL_DEFAULTS["lag"][0]


def test_preset_with_rotor_cogging_and_current_loop():
    b = torsional_bench(
        rotor_fraction=0.3,
        hub_hz=200.0,
        encoder="rotor",
        cog_amplitude=0.1,
        substeps=8,
        current_loop_hz=800.0,
        current_loop_zeta=0.3,
    )
    assert b.model.coordinate_names == ("phi_m", "phi1", "phi2")
    assert b.plant.friction[0].coordinate == "phi_m"  # the motor bearing
    assert b.sensor.coordinate == "phi_m"
    assert b.actuator.current_loop == (800.0, 0.3) and b.actuator.lag is None
    assert "lag" not in b.description
    for k in DRIVE_TRAIN_DEFAULTS:
        assert k in b.description
    assert b.description["hub_hz"]["source"] == "override"
    assert b.description["hub_zeta"]["source"].startswith("hypothesis")
    b.blocks(1e-3)  # 8 substeps resolve the hub mode at 1 kHz
    with pytest.raises(BenchError, match=r"substeps: 2 per 0\.001 s sample is too coarse"):
        b.blocks(1e-3, substeps=2)
    fly = torsional_bench(rotor_fraction=0.3, hub_hz=200.0, substeps=8)
    assert fly.sensor.coordinate == "phi1"
    with pytest.raises(BenchError, match="unknown key"):
        torsional_bench(hub_frequency=3.0)
