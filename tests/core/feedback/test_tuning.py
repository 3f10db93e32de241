"""propose_funnel and derivative_noise: the noise levels against a Monte-Carlo run of the
observer, the nominal check able to fail, and the proposal for the three-inertia chain."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core.controller import FunnelError
from servofunnel.core.feedback.higher_order import DerivativeObserver
from servofunnel.core.feedback.tuning import derivative_noise, propose_funnel
from servofunnel.core.reference import PolynomialTransition
from servofunnel.core.systems import planar_crane
from servofunnel.core.systems.three_mass import three_mass_chain

REF = PolynomialTransition(0.0, 10.0, 0.0, 4.0)


@pytest.mark.parametrize(("order", "bandwidth"), [(2, 50.0), (3, 10.0), (3, 100.0)])
def test_derivative_noise_matches_a_monte_carlo_run_of_the_observer(order, bandwidth):
    """The Lyapunov solution against the observer driven by 200000 noise samples."""
    dt, sigma = 1e-3, 0.1
    obs = DerivativeObserver(order, dt, bandwidth)
    rng = np.random.default_rng(1)
    noise = sigma * rng.standard_normal(200_000)
    xi = np.zeros(order)
    out = np.empty((noise.size, order))
    for k, e in enumerate(noise):  # xi_k = A xi + L (e_k - (A xi)_0)
        pred = obs.A @ xi
        xi = pred + obs.L * (e - pred[0])
        out[k] = xi
    emp = out[1000:].std(axis=0)
    np.testing.assert_allclose(derivative_noise(order, dt, bandwidth, sigma), emp, rtol=0.03)


def test_derivative_noise_grows_with_the_bandwidth_and_is_linear_in_sigma():
    a = derivative_noise(3, 1e-3, 10.0, 0.1)
    b = derivative_noise(3, 1e-3, 20.0, 0.1)
    assert np.all(b[1:] > a[1:])
    np.testing.assert_allclose(derivative_noise(3, 1e-3, 10.0, 0.2), 2 * a, rtol=1e-12)


def test_the_nominal_check_fails_a_too_strong_feedback():
    """One try only: the first proposal (scale input_bound / 35) leaves the funnel."""
    p = propose_funnel(
        three_mass_chain(), REF, 1000.0, 6.0, input_bound=10.0, noise_std=0.1, max_tries=1
    )
    assert not p.holds and len(p.tries) == 1
    tr = p.tries[0]
    assert tr.t_exit is not None and 0.0 < tr.t_exit < 6.0
    assert "||w_3||" in tr.reason
    assert tr.scale == pytest.approx(10.0 / 35.0)


def test_proposal_for_the_three_inertia_chain_holds_and_records_its_tries():
    p = propose_funnel(three_mass_chain(), REF, 1000.0, 6.0, input_bound=10.0, noise_std=0.1)
    assert p.relative_degree == 3 and p.holds
    assert p.bandwidth == 10.0  # rate / 100
    sig = derivative_noise(3, 1e-3, 10.0, 0.1)
    np.testing.assert_allclose(p.noise_levels, sig)
    first = p.tries[0]
    assert first.c == pytest.approx(max(3.0 * sig.sum(), 1e-6))
    for a, b in zip(p.tries, p.tries[1:]):  # each failed try: scale / 4, funnel x 1.5
        assert not a.holds and b.scale == pytest.approx(a.scale / 4)
        assert b.c == pytest.approx(1.5 * a.c) and b.s == pytest.approx(1.5 * a.s)
    last = p.tries[-1]
    assert last.holds and last.t_exit is None and last.max_w_norm < 1.0
    assert p.funnel.c == last.c and p.scale == last.scale
    ctrl = p.controller(REF)
    assert ctrl.relative_degree == 3 and ctrl.scale == p.scale and ctrl.bandwidth == 10.0


def test_bad_arguments_are_named():
    m = three_mass_chain()
    with pytest.raises(FunnelError, match="noise_std"):
        propose_funnel(m, REF, 1000.0, 6.0, input_bound=1.0, noise_std=-1.0)
    with pytest.raises(FunnelError, match="input_bound"):
        propose_funnel(m, REF, 1000.0, 6.0, input_bound=0.0)
    with pytest.raises(FunnelError, match="t_end"):
        propose_funnel(m, REF, 1000.0, 0.0, input_bound=1.0)
    with pytest.raises(FunnelError, match="one input and one output"):
        propose_funnel(planar_crane(), REF, 1000.0, 1.0, input_bound=1.0)
    with pytest.raises(FunnelError, match="bandwidth"):
        derivative_noise(3, 1e-3, float("inf"), 0.1)
