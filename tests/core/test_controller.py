"""The controller base: every controller's step is safe, and a new controller is its law.

Every built-in controller (first order, higher order with estimated and measured
derivatives, sampled-data, learning, two-degree-of-freedom with an online or table
feedforward or none) is checked for the same step contract, under both boundary policies:
non-finite or malformed measurements raise typed errors and leave the controller exactly
as it was (a twin that never saw the bad sample gives the same next input), a non-finite
law output is refused, and a boundary violation raises only under ``"raise"``.
"""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from servofunnel.core.controller import (
    FunnelViolation,
    MeasurementError,
    NonFiniteMeasurement,
    NonFiniteOutput,
    RelativeDegreeWarning,
    SampledController,
)
from servofunnel.core.feedback import (
    ConstantFunnel,
    ErrorVariableViolation,
    ExponentialFunnel,
    FunnelController,
    FunnelControllerR,
    HigherOrderFunnelController,
    SampledFunnelController,
)
from servofunnel.core.feedforward import (
    FeedforwardTable,
    LearningFeedforward,
    ServoConstraintFeedforward,
)
from servofunnel.core.protocols import Feedforward, FeedforwardLookup
from servofunnel.core.reference import ConstantReference, PolynomialTransition, paper_reference
from servofunnel.core.systems import torsional_oscillator
from servofunnel.core.twodof import TwoDOFController

DT = 1e-3
REF = paper_reference()
FUNNEL = ExponentialFunnel(5.0, 0.3, 0.3)
POLICIES = ("raise", "saturate")


def _ffw():
    return ServoConstraintFeedforward(torsional_oscillator(), REF, DT)


def _table():
    table = FeedforwardTable(_ffw().solve(1.0))
    table.reference, table.m = REF, 1
    return table


def _fo(ob):
    return FunnelController(REF, FUNNEL, on_boundary=ob)


MAKERS = {
    "first_order": _fo,
    "higher_order": lambda ob: HigherOrderFunnelController(
        REF, FUNNEL, relative_degree=2, bandwidth=200.0, on_boundary=ob
    ),
    "higher_order_measured": lambda ob: HigherOrderFunnelController(
        REF, FUNNEL, relative_degree=2, derivatives="measured", on_boundary=ob
    ),
    "sampled": lambda ob: SampledFunnelController(REF, FUNNEL, lam=0.3, beta=0.5, on_boundary=ob),
    "learning": lambda ob: LearningFeedforward(_ffw(), _fo(ob)),
    "twodof_online": lambda ob: TwoDOFController(_ffw(), _fo(ob), f_act=0.08, f_fric=0.16),
    "twodof_table": lambda ob: TwoDOFController(_table(), _fo(ob), f_act=0.08),
    "twodof_ffw_only": lambda ob: TwoDOFController(_ffw(), None, f_act=0.08),
}


def _y(ctrl, t, offset=0.05):
    """A measurement for ``ctrl`` at ``t`` (with the derivative for measured mode)."""
    y = REF(t) + offset
    if ctrl.n_in == 2:
        return np.concatenate([y, REF(t, 1)])
    return y


@pytest.mark.parametrize("ob", POLICIES)
@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_non_finite_and_malformed_inputs_raise_and_change_nothing(kind, ob):
    ctrl, twin = MAKERS[kind](ob), MAKERS[kind](ob)
    ctrl.reset(0.0, DT)
    twin.reset(0.0, DT)
    for k in range(3):
        t = k * DT
        np.testing.assert_array_equal(ctrl.step(t, _y(ctrl, t)), twin.step(t, _y(twin, t)))
    t = 3 * DT
    good = _y(ctrl, t)
    bad_inputs = [
        (t, np.full_like(good, np.nan), NonFiniteMeasurement),
        (t, np.full_like(good, np.inf), NonFiniteMeasurement),
        (t, np.concatenate([good[:-1], [-np.inf]]), NonFiniteMeasurement),
        (t, [math.nan] * good.size, NonFiniteMeasurement),  # a list: the general path
        (np.float64(math.nan), good, NonFiniteMeasurement),
        (math.nan, good, NonFiniteMeasurement),
        (math.inf, good, NonFiniteMeasurement),
        (t, [*good, 0.0], MeasurementError),  # one entry too many
        (t, "0.1", MeasurementError),
        (t, np.array(["a"] * good.size), MeasurementError),
        ("soon", good, MeasurementError),
    ]
    for bt, by, err in bad_inputs:
        with pytest.raises(err) as info:
            ctrl.step(bt, by)
        assert type(info.value) is err, (bt, by)
        assert "\n" not in str(info.value)
        assert isinstance(info.value, ValueError)  # a UserError: one line in the CLI
    # nothing changed: the next input equals that of a twin that never saw the bad samples
    for k in range(3, 6):
        t = k * DT
        u = ctrl.step(t, _y(ctrl, t)).copy()
        np.testing.assert_array_equal(u, twin.step(t, _y(twin, t)))
        assert np.all(np.isfinite(u))
    for name in ctrl.log_names:
        np.testing.assert_array_equal(ctrl.last[name], twin.last[name], err_msg=name)


@pytest.mark.parametrize("ob", POLICIES)
def test_non_finite_law_output_is_refused(ob):
    """|e| = 1e308 overflows ||e||^2: the clamped gain times e is -inf, never returned."""
    ctrl = FunnelController(REF, FUNNEL, on_boundary=ob)
    ctrl.reset(0.0, DT)
    ctrl.step(0.0, REF(0.0))
    with pytest.raises(
        NonFiniteOutput, match=r"non-finite input or state at t=0\.001 s \(u = \[-inf\]"
    ):
        ctrl.step(DT, np.array([1e308]))


@pytest.mark.parametrize("kind", sorted(MAKERS))
def test_raise_policy_raises_and_saturate_continues(kind):
    """Outside the funnel (|e| = 6 > psi(0.002) = 5.29): raise vs flag, same logged sample."""
    t = 2 * DT
    out = {}
    for ob in POLICIES:
        ctrl = MAKERS[kind](ob)
        ctrl.reset(0.0, DT)
        ctrl.step(0.0, _y(ctrl, 0.0))
        ctrl.step(DT, _y(ctrl, DT))
        y = _y(ctrl, t, offset=6.0)
        has_funnel = not kind.endswith("ffw_only")
        if ob == "raise" and has_funnel:
            with pytest.raises(FunnelViolation) as info:
                ctrl.step(t, y)
            err = info.value
            assert err.t == t and not err.initial
            assert err.value >= err.bound
        else:
            u = ctrl.step(t, y)
            assert np.all(np.isfinite(u))
        out[ob] = {n: ctrl.last[n].copy() for n in ctrl.log_names}
        assert out[ob]["outside"][0] == (1.0 if has_funnel else 0.0)
    for name in out["raise"]:  # the violating sample is logged before raising
        np.testing.assert_array_equal(out["raise"][name], out["saturate"][name], err_msg=name)


def test_measured_derivatives_refuse_a_lone_output():
    ctrl = HigherOrderFunnelController(
        ConstantReference(0.0), ConstantFunnel(1.0), relative_degree=3, derivatives="measured"
    )
    ctrl.reset(0.0, DT)
    assert ctrl.n_in == 3
    with pytest.raises(MeasurementError, match=r"y must have 3 entries, got shape \(1,\)"):
        ctrl.step(0.0, [5.0])  # never spread over y' and y''
    with pytest.raises(MeasurementError, match="3 entries"):
        ctrl.step(0.0, 5.0)
    u = ctrl.step(0.0, [0.1, 0.0, 0.0])
    assert np.isfinite(u[0])


def test_violation_names_the_error_variable_that_reached_its_bound():
    """w_1 = e/psi = 0.1, w_2 = e'/psi + w_1/(1 - w_1^2) = 1.2 + 0.10101..: ||w_2|| >= 1."""
    ctrl = HigherOrderFunnelController(
        ConstantReference(0.0), ConstantFunnel(0.5), relative_degree=2, derivatives="measured"
    )
    ctrl.reset(0.0, DT)
    with pytest.raises(ErrorVariableViolation) as info:
        ctrl.step(0.0, [0.05, 0.6])
    err = info.value
    w2 = 0.6 / 0.5 + 0.1 / (1 - 0.01)
    assert isinstance(err, FunnelViolation) and err.initial
    assert (err.variable, err.bound) == ("||w_2||", 1.0)
    assert err.value == pytest.approx(w2, rel=1e-14)
    assert err.norm == pytest.approx(0.05) and err.norm < err.psi  # |e| itself is inside
    assert f"||w_2|| = {w2:.6g} >= 1" in str(err)
    # the same message through the two-degree-of-freedom controller's log
    both = TwoDOFController(None, HigherOrderFunnelController(
        ConstantReference(0.0), ConstantFunnel(0.5), relative_degree=2, derivatives="measured"
    ))  # fmt: skip
    both.reset(0.0, DT)
    with pytest.raises(ErrorVariableViolation, match=r"\|\|w_2\|\| = 1\.30101"):
        both.step(0.0, [0.05, 0.6])


def test_first_order_violation_carries_variable_and_value():
    ctrl = FunnelController(ConstantReference(1.0), ConstantFunnel(0.5))
    ctrl.reset(0.0, DT)
    ctrl.step(0.0, [1.1])
    with pytest.raises(FunnelViolation) as info:
        ctrl.step(DT, [1.75])
    err = info.value
    assert (err.variable, err.value, err.bound, err.t) == ("||e||", 0.75, 0.5, DT)


def test_twodof_step_checks_the_feedforward_grid_and_resync_is_explicit():
    a = TwoDOFController(_ffw(), _fo("saturate"), f_act=0.08)
    b = TwoDOFController(_ffw(), _fo("saturate"), f_act=0.08)
    a.reset(0.0, DT)
    b.reset(0.0, DT)
    y = REF(0.0)
    a.step(0.0, y)
    with pytest.raises(ValueError, match="does not match the solver's time"):
        a.step(0.5, y)  # silently advancing one step would be wrong by 499 steps
    with pytest.raises(ValueError, match="does not match"):
        a.step(0.0, y)  # the same sample twice
    for t in (0.5 * DT, -DT, math.nan):
        with pytest.raises(MeasurementError, match="grid point"):
            a.resync(DT + t)
    assert a.resync(5 * DT) == 4
    for k in range(6):
        b.step(k * DT, REF(k * DT))
    a.step(5 * DT, REF(5 * DT))
    assert a.last["u_ffw"][0] == b.last["u_ffw"][0]
    assert a.last["u"][0] == b.last["u"][0]
    # a table has no state: any time in its span is fine
    c = TwoDOFController(_table(), None)
    c.reset(0.0, DT)
    c.step(0.5, y)
    assert c.resync(0.7) == 0


def test_relative_degree_warning():
    angle = torsional_oscillator(output="angle")
    ref = PolynomialTransition(0.0, 1.0, 0.0, 2.0)
    ffw = ServoConstraintFeedforward(angle, ref, DT)
    with pytest.warns(RelativeDegreeWarning, match=r"relative degree 1, but output .* degree 2"):
        TwoDOFController(ffw, FunnelController(ref, FUNNEL))
    with pytest.warns(RelativeDegreeWarning, match="HigherOrderFunnelController"):
        LearningFeedforward(ffw, FunnelController(ref, FUNNEL), direction_order=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RelativeDegreeWarning)
        TwoDOFController(ffw, HigherOrderFunnelController(ref, FUNNEL, relative_degree=2))
        TwoDOFController(_ffw(), FunnelController(REF, FUNNEL))  # velocity output: degree 1


def test_protocols_and_deprecated_name():
    assert isinstance(_ffw(), Feedforward) and not isinstance(_ffw(), FeedforwardLookup)
    assert isinstance(_table(), FeedforwardLookup) and not isinstance(_table(), Feedforward)
    with pytest.warns(DeprecationWarning, match="HigherOrderFunnelController"):
        old = FunnelControllerR(REF, FUNNEL, relative_degree=2)
    assert isinstance(old, HigherOrderFunnelController)
    with pytest.raises(TypeError, match="SampledController"):
        TwoDOFController(None, object())


def test_every_builtin_controller_is_a_law_on_the_base():
    for make in MAKERS.values():
        ctrl = make("saturate")
        assert isinstance(ctrl, SampledController)
        for name in ("reset", "step", "sample_block", "exogenous"):
            assert getattr(type(ctrl), name) is getattr(SampledController, name) or name == "reset"


def test_walkthrough_executes(tmp_path, monkeypatch):
    """docs/add-a-controller.md: every python block runs, in order."""
    doc = Path(__file__).resolve().parents[2] / "docs" / "add-a-controller.md"
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), re.S)
    assert len(blocks) >= 4
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"add-a-controller.md block {i + 1}", "exec"), ns)
    assert issubclass(ns["SaturatedProportional"], SampledController)


def test_block_name_is_checked_and_used_verbatim():
    class Renamed(FunnelController):
        block_name = "NAME_NX_NY_NW_NU_OUTSIDE"  # the C template's placeholders, as a name

    a, b = Renamed(REF, FUNNEL), FunnelController(REF, FUNNEL)
    a.reset(0.0, DT)
    b.reset(0.0, DT)
    for k in range(5):
        y = REF(k * DT) + 0.1
        np.testing.assert_array_equal(a.step(k * DT, y), b.step(k * DT, y))

    class Bad(FunnelController):
        block_name = "sat-p"

    with pytest.raises(TypeError, match="block_name must be a C identifier"):
        Bad(REF, FUNNEL)
