"""The sampled-data simulator: semantics, cross-checks, events, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from servofunnel.core.feedback import ExponentialFunnel, FunnelController, paper_funnel
from servofunnel.core.feedforward import ServoConstraintFeedforward
from servofunnel.core.protocols import Controller
from servofunnel.core.reference import paper_reference
from servofunnel.core.systems import torsional_oscillator
from servofunnel.core.twodof import TwoDOFController
from servofunnel.sim.bench.presets import torsional_bench
from servofunnel.sim.simulator import Simulator, simulate
from servofunnel.sim.twin import BenchTwin

IDEAL = dict(
    sensor="ideal", noise_std=0.0, Fc=0.0, Fs=0.0, lag=None, delay=0, gain=1.0, saturation=None
)


def _ffw_only(rate):
    ref = paper_reference()
    ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, 1.0 / rate)
    return TwoDOFController(ffw, None, reference=ref)


def test_feedforward_alone_tracks_ideal_bench_error_shrinks_with_dt():
    """Matched model, ideal sensor, no friction: the error is the discretisation error."""
    bench = torsional_bench(**IDEAL)
    errs = []
    for rate in (500.0, 1000.0, 2000.0):
        res = simulate(bench, _ffw_only(rate), rate, 15.0)
        assert res.status == "ok"
        errs.append(np.max(np.abs(res.e_true)))
    assert errs[0] > errs[1] > errs[2]
    # implicit Euler: first order in dt
    assert errs[0] / errs[1] == pytest.approx(2.0, rel=0.2)
    assert errs[1] / errs[2] == pytest.approx(2.0, rel=0.2)
    assert errs[2] < 0.01 * 4 * np.pi


@pytest.mark.parametrize("name", ["P_fb1", "P_fb2", "P_fb3", "P_fb4", "P_fb5"])
def test_feedback_alone_at_10khz_stays_in_funnel(name):
    bench = torsional_bench(sensor="ideal", noise_std=0.0, lag=None, delay=0)
    ref = paper_reference()
    fb = FunnelController(ref, paper_funnel(name), on_boundary="saturate")
    res = simulate(bench, TwoDOFController(None, fb), 10_000.0, 15.0)
    assert res.status == "ok"
    assert np.all(np.abs(res.e) < res.psi)


def test_compiled_path_equals_python_path(run_both):
    """The symbolic sample block and the Python step() path give the same run."""
    bench = torsional_bench()
    ref = paper_reference()

    def make():
        ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, 1e-3)
        fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
        return TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16)

    a, b = run_both(bench, make, 1000.0, 3.0, seed=3)
    assert a.status == b.status == "ok"
    for name in ("y", "y_true", "u", "u_ffw", "u_fb", "psi", "tau", "q", "v"):
        np.testing.assert_allclose(a[name], b[name], rtol=1e-9, atol=1e-12, err_msg=name)


def test_seeded_runs_are_bit_identical_and_seeds_differ():
    bench = torsional_bench()
    ref = paper_reference()
    fb = FunnelController(ref, ExponentialFunnel(5.0, 0.1, 0.5), on_boundary="saturate")
    sim = Simulator(bench, TwoDOFController(None, fb), 2000.0)
    a, b, c = sim.run(2.0, seed=7), sim.run(2.0, seed=7), sim.run(2.0, seed=8)
    assert np.array_equal(a.y, b.y) and np.array_equal(a.u, b.u)
    assert not np.array_equal(a.y, c.y)


def test_sampling_semantics_delay_and_hold():
    """u_k acts over [t_k, t_k+dt) after exactly `delay` samples, held (ZOH)."""

    class Pulse(Controller):
        m = 1
        log_names = ("u",)
        reference = paper_reference()

        def reset(self, t0=0.0, dt=None):
            self.k = 0
            self._u = np.zeros(1)

        def step(self, t, y):
            self._u[0] = 1.0 if self.k == 5 else 0.0
            self.k += 1
            return self._u

        @property
        def last(self):
            return {"u": self._u}

    for delay in (0, 1, 3):
        bench = torsional_bench(**{**IDEAL, "delay": delay})
        res = simulate(bench, Pulse(), 1000.0, 0.02)
        tau = res.tau
        assert np.flatnonzero(tau).tolist() == [5 + delay]
        # the plant velocity responds only after the pulse was applied
        v1 = res.v[:, 0]
        assert np.all(v1[: 6 + delay] == 0.0) and v1[6 + delay] > 0.0
        # exact impulse response over one held period: dv1 = tau*dt/I1 (+ spring, tiny)
        assert v1[6 + delay] == pytest.approx(1e-3 / 0.136, rel=1e-3)


def test_left_funnel_ends_run_and_keeps_data():
    """Feedback with a funnel far too tight for the rate leaves it; the run is a result."""
    bench = torsional_bench()
    ref = paper_reference()
    fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.03), on_boundary="saturate")
    res = simulate(bench, TwoDOFController(None, fb), 250.0, 15.0)
    assert res.status == "left_funnel"
    ev = [e for e in res.events if e.kind == "left_funnel"]
    assert len(ev) == 1 and ev[0].t == pytest.approx(res.t[-1])
    assert np.linalg.norm(res.e[-1]) >= res.psi[-1]
    assert np.all(np.abs(res.e[:-1]) < res.psi[:-1])
    assert len(res.t) < 15 * 250 + 1


def test_bench_twin_matches_simulator():
    """Stepping the twin by hand with the controller gives the simulator's run."""
    bench = torsional_bench()
    ref = paper_reference()

    def make():
        fb = FunnelController(ref, ExponentialFunnel(5.0, 0.1, 0.5), on_boundary="saturate")
        return TwoDOFController(None, fb)

    res = simulate(bench, make(), 1000.0, 1.0, seed=2)
    twin = BenchTwin(bench, 1000.0)
    twin.reset(seed=2, duration=1.0)
    ctrl = make()
    ctrl.reset(0.0, 1e-3)
    ys = []
    for _ in range(len(res.t)):
        y = twin.measure().copy()
        ys.append(y[0])
        twin.apply(ctrl.step(twin.t, y))
    np.testing.assert_allclose(ys, res.y, rtol=1e-9, atol=1e-12)


def test_bad_rate_and_duration_are_clear_errors():
    bench = torsional_bench()
    with pytest.raises(ValueError, match="rate must be > 0"):
        Simulator(bench, _ffw_only(1000.0), 0.0)
    sim = Simulator(bench, _ffw_only(1000.0), 1000.0)
    with pytest.raises(ValueError, match="duration must be > 0"):
        sim.run(-1.0)


def test_casadi_vm_fallback_matches_compiled(monkeypatch):
    """Without a C compiler the same composed map runs on CasADi's VM, same result."""
    bench = torsional_bench()
    ref = paper_reference()

    def make():
        fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.3), on_boundary="saturate")
        ffw = ServoConstraintFeedforward(torsional_oscillator(), ref, 1e-3)
        return TwoDOFController(ffw, fb, f_act=0.08, f_fric=0.16)

    a = simulate(bench, make(), 1000.0, 0.3, seed=1)
    monkeypatch.setenv("SERVOFUNNEL_BACKEND", "casadi")
    sim = Simulator(bench, make(), 1000.0)
    assert sim._lib.lib is None  # really the VM
    b = sim.run(0.3, seed=1)
    for name in ("y", "u", "tau", "q", "v"):
        np.testing.assert_allclose(a[name], b[name], rtol=1e-9, atol=1e-12, err_msg=name)


def test_mimo_bench_and_funnel():
    """Two inputs, two outputs: vector signals, Euclidean funnel, ZOH semantics hold.

    Two masses joined by a spring, a force on each, both velocities tracked (to a common
    final speed: diverging speeds would need an unbounded spring force).
    """
    import casadi as ca

    from servofunnel import MultibodyModel, PolynomialTransition
    from servofunnel.sim.bench import Actuator, Bench, IdealSensor, Plant

    q, v, u = ca.SX.sym("q", 2), ca.SX.sym("v", 2), ca.SX.sym("u", 2)
    k, d = 20.0, 0.1
    s = -k * (q[0] - q[1]) - d * (v[0] - v[1])
    model = MultibodyModel(
        q, v, u, ca.diag(ca.DM([1.0, 2.0])), ca.vertcat(s, -s), ca.DM.eye(2), v, name="two_mass"
    )
    bench = Bench(
        model=model,
        plant=Plant(model, substeps=2),
        actuator=Actuator(gain=1.0, saturation=None, delay=0),
        sensor=IdealSensor(noise_std=0.0),
    )
    ref = PolynomialTransition([0.0, 0.0], [1.0, 1.0], 0.0, 2.0)
    fb = FunnelController(ref, ExponentialFunnel(1.0, 1.0, 0.1), on_boundary="saturate")
    res = simulate(bench, TwoDOFController(None, fb), 5000.0, 3.0)
    assert res.status == "ok"
    assert res.u.shape == (len(res.t), 2) and res.tau.shape == (len(res.t), 2)
    assert np.all(np.linalg.norm(res.e, axis=1) < res.psi)
    np.testing.assert_allclose(res.tau, res.u, rtol=0, atol=0)  # gain 1, no delay: tau = u
    assert np.linalg.norm(res.e[-1]) < 0.1


def test_newton_failure_of_the_feedforward_is_a_result_not_a_crash():
    """A feedforward step that does not converge ends the run with its time and residual."""
    import casadi as ca

    from servofunnel import MultibodyModel, PolynomialTransition
    from servofunnel.sim.bench import Actuator, Bench, IdealSensor, Plant

    q, v, u = ca.SX.sym("q"), ca.SX.sym("v"), ca.SX.sym("u")
    pendulum = MultibodyModel(
        q, v, u, ca.SX(1.0), -9.81 * ca.sin(q), ca.SX(1.0), q, name="pendulum"
    )
    bench = Bench(
        model=pendulum,
        plant=Plant(pendulum),
        sensor=IdealSensor(),
        actuator=Actuator(gain=1.0, saturation=None, delay=0),
    )
    ref = PolynomialTransition(0.0, 1.0, 0.0, 1.0)
    ffw = ServoConstraintFeedforward(pendulum, ref, 1e-3, max_iter=1, tol=1e-15)
    res = simulate(bench, TwoDOFController(ffw, None), 1000.0, 1.0)
    assert res.status == "newton_failed"
    (ev,) = res.events
    assert ev.kind == "newton_failed" and ev.t > 0
    assert ev.values["iterations"] == 1 and ev.values["residual"] > 1e-15
    # the samples before the failing step ran and are kept, as online in the loop
    assert len(res.t) == round(ev.t / 1e-3) - 1 and res.t[-1] < ev.t
    assert np.all(np.isfinite(res.u_ffw)) and res.y_ref[-1] > 0
    assert f"{ev.t:.6g}" in ev.message or "t=" in ev.message


def test_rebind_reuses_the_map_for_new_numbers_only():
    ref = paper_reference()

    def ctrl(c=0.3):
        fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, c), on_boundary="saturate")
        return TwoDOFController(None, fb)

    sim = Simulator(torsional_bench(), ctrl(), 1000.0)
    # new numbers (true inertia, friction level, funnel): same code, rebound
    bench2 = torsional_bench(I1=0.15, Fc=1.5)
    assert sim.rebind(bench2, ctrl(0.4)) is None
    a = sim.run(1.0, seed=3)
    b = simulate(bench2, ctrl(0.4), 1000.0, 1.0, seed=3)
    for name in ("y", "u", "q", "v", "psi"):
        assert np.array_equal(a[name], b[name]), name
    # a new structure (two samples of delay instead of one) is refused, nothing changes
    assert sim.rebind(torsional_bench(delay=2), ctrl()) == "actuator"
    assert sim.bench is bench2


def test_stop_on_exit_false_records_every_exit_and_reentry():
    """Carrying on after an exit: all samples, status left_funnel, one event per crossing."""
    bench = torsional_bench()
    ref = paper_reference()
    fb = FunnelController(ref, ExponentialFunnel(5.0, 0.3, 0.03), on_boundary="saturate")
    res = Simulator(bench, TwoDOFController(None, fb), 250.0, stop_on_exit=False).run(15.0)
    assert len(res.t) == 15 * 250 + 1  # every sample ran
    assert res.status == "left_funnel"
    # independent of the controller's flag: outside means ||e|| >= psi
    outside = np.abs(res.e) >= res.psi
    assert outside.sum() > 10
    changes = np.flatnonzero(outside != np.concatenate([[False], outside[:-1]]))
    kinds = [ev.kind for ev in res.events]
    assert [ev.t for ev in res.events] == pytest.approx(res.t[changes].tolist())
    assert kinds == [("left_funnel", "reentered_funnel")[i % 2] for i in range(len(changes))]
    assert kinds.count("reentered_funnel") >= 1
    first = res.events[0]
    assert first.values["e_norm"] >= first.values["psi"]
    assert "stop_on_exit = false" in first.message


def test_stop_on_exit_false_inside_the_funnel_stays_ok():
    bench = torsional_bench(sensor="ideal", noise_std=0.0, lag=None, delay=0)
    ref = paper_reference()
    fb = FunnelController(ref, paper_funnel("P_fb1"), on_boundary="saturate")
    res = Simulator(bench, TwoDOFController(None, fb), 2000.0, stop_on_exit=False).run(2.0)
    assert res.status == "ok" and res.events == ()


def test_backend_option():
    bench = torsional_bench()
    ctrl = _ffw_only(1000.0)
    with pytest.raises(ValueError, match="backend must be one of"):
        Simulator(bench, ctrl, 1000.0, backend="fortran")

    class NoBlock(TwoDOFController):
        def sample_block(self, dt):
            return None

    with pytest.raises(ValueError, match="no symbolic sample block"):
        Simulator(
            bench,
            NoBlock(None, FunnelController(paper_reference(), paper_funnel("P_fb1"))),
            1000.0,
            backend="compiled",
        )
    compiled = Simulator(bench, ctrl, 1000.0)
    assert compiled.compiled_controller
    with pytest.raises(RuntimeError, match="only on the Python path"):
        compiled.measure(
            0.0, compiled.initial_state(), np.zeros(compiled.layout.n_w), compiled.parameters(0.0)
        )
    assert not Simulator(bench, ctrl, 1000.0, backend="python").compiled_controller


def test_twin_uses_the_public_seam_only():
    """BenchTwin reaches no private simulator attribute (its source says so)."""
    import inspect
    import re

    from servofunnel.sim import twin

    src = inspect.getsource(twin)
    assert not re.findall(r"_sim\._\w+", src)


def test_short_runs_get_windows_from_their_length_not_silent_nan():
    """A 3 s run: windows [0, 2] and [2, 3] (the reference's 10 s transition is beyond
    it), all four metrics finite; an empty window warns instead of a silent NaN."""
    import warnings

    from servofunnel.sim.results import MetricWindowWarning, Result

    res = simulate(torsional_bench(), _ffw_only(1000.0), 1000.0, 3.0)
    assert res.meta["transient"] == [0.0, 2.0] and res.meta["stationary"] == [2.0, 3.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", MetricWindowWarning)
        m = res.metrics()
    assert all(np.isfinite(v) for v in m.values())
    full = simulate(torsional_bench(), _ffw_only(1000.0), 1000.0, 15.0)
    assert full.meta["transient"] == [0.0, 10.0] and full.meta["stationary"] == [10.0, 15.0]
    bare = Result(res.t, {"u": res.u, "e": res.e})  # no windows: the paper's, empty here
    with pytest.warns(MetricWindowWarning, match=r"stationary window \[10, 15\]"):
        assert np.isnan(bare.metrics()["e_sum_s"])


def test_a_bench_composed_in_code_is_described_value_by_value(tmp_path):
    import json

    import casadi as ca

    from servofunnel import MultibodyModel, PolynomialTransition
    from servofunnel.sim.bench import Actuator, Bench, IdealSensor, Plant

    q, v, u = ca.SX.sym("q"), ca.SX.sym("v"), ca.SX.sym("u")
    model = MultibodyModel(q, v, u, ca.SX(1.0), -4.0 * q, ca.SX(1.0), v, name="osc")
    bench = Bench(
        model=model,
        plant=Plant(model, substeps=3),
        actuator=Actuator(gain=2.5, saturation=None, delay=1),
        sensor=IdealSensor(noise_std=0.01),
    )
    ref = PolynomialTransition(0.0, 1.0, 0.0, 1.0)
    fb = FunnelController(ref, ExponentialFunnel(1.0, 1.0, 0.5), on_boundary="saturate")
    res = simulate(bench, TwoDOFController(None, fb), 1000.0, 0.5)
    d = res.meta["bench"]
    assert d["model"]["value"] == "osc" and res.meta["model"] == "osc"
    assert d["actuator.gain"]["value"] == 2.5 and d["actuator.delay"]["value"] == 1
    assert d["sensor"]["value"] == "IdealSensor" and d["sensor.noise_std"]["value"] == 0.01
    assert d["plant.substeps"]["value"] == 3 and "plant.method" in d
    assert {e["source"] for e in d.values()} == {"given in code"}
    run = json.loads((res.save(tmp_path / "r") / "run.json").read_text())
    assert run["meta"]["bench"]["actuator.gain"]["value"] == 2.5
    assert run["meta"]["controller"] == "TwoDOFController"
    # a preset keeps its own documented sources
    preset = simulate(torsional_bench(), _ffw_only(1000.0), 1000.0, 0.1).meta["bench"]
    assert preset["I1"]["source"] != "given in code"


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"duration": "x"}, "duration must be a number, got 'x'"),
        ({"duration": True}, "duration must be a number"),
        ({"duration": 1.0, "seed": "s"}, "seed must be an integer >= 0, got 's'"),
        ({"duration": 1.0, "seed": -1}, "seed must be an integer >= 0"),
        ({"duration": 1.0, "q0": "ab"}, "q0 must be a sequence of numbers"),
        ({"duration": 1.0, "v0": [[0.0], "x"]}, "v0 must be a sequence of numbers"),
    ],
)
def test_bad_run_arguments_are_clear_errors_not_numpy_messages(kw, needle):
    sim = Simulator(torsional_bench(), _ffw_only(1000.0), 1000.0)
    with pytest.raises(ValueError, match=None) as info:
        sim.run(**kw)
    assert needle in str(info.value)


def test_a_run_too_large_for_memory_is_refused_before_allocating():
    import tracemalloc

    sim = Simulator(torsional_bench(), _ffw_only(1000.0), 1000.0, max_memory=2**20)
    tracemalloc.start()
    with pytest.raises(ValueError, match=r"samples need about .* above max_memory"):
        sim.run(3600.0)  # 3.6e6 samples: ~1.6 GiB of arrays
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 2**20  # refused before the arrays were allocated
    assert len(sim.run(0.5)) == 501  # a small run fits
    with pytest.raises(ValueError, match="max_memory must be > 0"):
        Simulator(torsional_bench(), _ffw_only(1000.0), 1000.0, max_memory=0)
