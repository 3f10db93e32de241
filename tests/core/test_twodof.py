"""The two-degree-of-freedom controller: combination law, parts, symbolic == Python."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel import (
    ConstantReference,
    ExponentialFunnel,
    FeedforwardTable,
    FunnelController,
    ServoConstraintFeedforward,
    TwoDOFController,
    paper_reference,
    torsional_oscillator,
)

DT = 1e-3


def parts(ref=None):
    ref = ref or paper_reference()
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, DT)
    fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
    return ref, ffw, fb


def test_combination_law_step_by_step():
    """u = f_act u_ffw + f_fric + u_fb, each part computed independently."""
    ref, ffw, fb = parts()
    ctrl = TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16)
    _, ffw2, fb2 = parts(ref)
    ctrl.reset(0.0, DT)
    ffw2.reset()
    fb2.reset(0.0, DT)
    rng = np.random.default_rng(0)
    for k in range(500):
        t = k * DT
        y = ref(t) + 0.05 * rng.standard_normal(1)
        u = ctrl.step(t, y).copy()
        u_ffw = ffw2.step().copy()
        u_fb = fb2.step(t, y).copy()
        assert u == pytest.approx(0.08 * u_ffw + 0.16 + u_fb, abs=1e-14)
        last = ctrl.last
        assert last["u_ffw"] == pytest.approx(u_ffw, abs=0)
        assert last["u_fb"] == pytest.approx(u_fb, abs=0)
        assert last["e"] == pytest.approx(y - ref(t), abs=1e-15)


def test_feedforward_only_logs_error_and_nan_funnel():
    ref, ffw, _ = parts()
    ctrl = TwoDOFController(ffw, None, f_act=0.3)
    ctrl.reset(0.0, DT)
    for k in range(10):
        ctrl.step(k * DT, np.array([0.5]))
    assert np.isnan(ctrl.last["psi"][0])
    assert ctrl.last["e"][0] == pytest.approx(0.5 - ref(9 * DT)[0])
    assert ctrl.last["u_fb"][0] == 0.0


def test_friction_offset_only_with_feedforward_and_reference_mode():
    _ref, _, fb = parts()
    ctrl = TwoDOFController(None, fb, f_fric=0.5)
    assert ctrl.f_fric == 0.0  # the offset belongs to the feedforward branch
    # reference mode: f_fric * sign(y_ref), the commanded direction of motion
    for value, sign in ((1.0, 1.0), (-1.0, -1.0), (0.0, 0.0)):
        const = ConstantReference(value)
        ffw = ServoConstraintFeedforward(
            torsional_oscillator(), const, DT, x0=(np.zeros(2), [value, value])
        )
        c2 = TwoDOFController(ffw, None, f_fric=0.16, friction_mode="reference")
        c2.reset(0.0, DT)
        u = c2.step(0.0, np.array([value]))
        assert u[0] == pytest.approx(c2.last["u_ffw"][0] + 0.16 * sign)


def test_table_feedforward_equals_online():
    ref, ffw, _fb = parts()
    table = FeedforwardTable(ffw.solve(2.0))
    table.reference, table.m = ref, 1
    a = TwoDOFController(ffw, None, f_act=0.1)
    b = TwoDOFController(table, None, f_act=0.1, reference=ref)
    a.reset(0.0, DT)
    b.reset(0.0, DT)
    for k in range(1500):
        assert a.step(k * DT, np.zeros(1))[0] == pytest.approx(
            b.step(k * DT, np.zeros(1))[0], abs=1e-15
        )


def test_sample_block_matches_step():
    """The symbolic block evaluated sample by sample equals step()."""
    ref, ffw, fb = parts()
    ctrl = TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16)
    blk = ctrl.sample_block(DT)
    t = np.arange(300) * DT
    W = blk.exo(t, np.random.default_rng(0))
    _, ffw2, fb2 = parts(ref)
    c2 = TwoDOFController(ffw2, fb2, f_act=0.08, f_fric=0.16)
    c2.reset(0.0, DT)
    x = blk.x0
    for k in range(len(t)):
        y = ref(t[k]) + 0.01 * np.sin(k)
        x, u, log = (np.asarray(a, dtype=float).ravel() for a in blk.fn(t[k], x, y, W[k], blk.p))
        u2 = c2.step(t[k], y)
        assert u[0] == pytest.approx(u2[0], rel=1e-12, abs=1e-14)
        names = blk.log_names
        assert log[names.index("u_ffw")] == pytest.approx(c2.last["u_ffw"][0], abs=1e-14)


def test_errors_are_clear():
    _ref, ffw, fb = parts()
    with pytest.raises(ValueError, match="needs a feedforward, a feedback, or both"):
        TwoDOFController()
    with pytest.raises(ValueError, match="friction_mode"):
        TwoDOFController(ffw, fb, friction_mode="sometimes")
    with pytest.raises(ValueError, match="f_act must be finite"):
        TwoDOFController(ffw, fb, f_act=float("nan"))
    ctrl = TwoDOFController(ffw, fb)
    with pytest.raises(RuntimeError, match="before reset"):
        ctrl.step(0.0, np.zeros(1))


def test_feedback_extra_signals_are_logged_on_both_paths():
    """A feedback's own signals (sampled-data funnel: ||w||, active) reach the log."""
    from servofunnel.core.feedback import SampledFunnelController
    from servofunnel.sim.bench import torsional_bench
    from servofunnel.sim.simulator import simulate

    class PythonOnly(TwoDOFController):
        def sample_block(self, dt):
            return None

    ref = paper_reference()

    def fb():
        return SampledFunnelController(
            ref, ExponentialFunnel(5.0, 0.3, 0.3), lam=0.3, beta=0.5, on_boundary="saturate"
        )

    ctrl = TwoDOFController(None, fb())
    assert "w_norm" in ctrl.log_names and "active" in ctrl.log_names
    a = simulate(torsional_bench(), ctrl, 1000.0, 1.0)
    b = simulate(torsional_bench(), PythonOnly(None, fb()), 1000.0, 1.0)
    for name in ("w_norm", "active", "u"):
        np.testing.assert_allclose(a[name], b[name], rtol=1e-9, atol=1e-12, err_msg=name)
    assert np.max(a["w_norm"]) > 0
