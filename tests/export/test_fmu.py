"""The FMUs: FMPy validates them, and the controller FMU driving the twin FMU in an FMPy
master loop reproduces ``servofunnel run`` of the same experiment (to 1e-9; measured:
the outputs agree bit for bit, the commands to rounding, because the run's compiled
controller takes y_ref from numpy and the FMU from the reference's symbolic form)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.export.export_helpers import needs_cc

fmpy = pytest.importorskip("fmpy", reason="fmpy (test extra) is not installed")
pytestmark = needs_cc


def _slave(path):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(path))
    s = FMU2Slave(
        guid=md.guid,
        unzipDirectory=extract(str(path)),
        modelIdentifier=md.coSimulation.modelIdentifier,
        instanceName=md.coSimulation.modelIdentifier,
    )
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return s, vr, md


def _master(ctrl_fmu, twin_fmu, dt, n, params=None):
    c, cv, _ = _slave(ctrl_fmu)
    tw, tv, _ = _slave(twin_fmu)
    for s in (c, tw):
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
    for name, val in (params or {}).items():
        c.setReal([cv[name]], [val])
    for s in (c, tw):
        s.exitInitializationMode()
    out = {k: np.zeros(n) for k in ("u", "y", "y_true", "u_ffw", "u_fb", "psi")}
    status = np.zeros(n, dtype=int)
    for k in range(n):
        t = k * dt
        y = tw.getReal([tv["y"]])[0]
        c.setReal([cv["y"]], [y])
        u, uf, ub, psi = c.getReal([cv["u"], cv["u_ffw"], cv["u_fb"], cv["psi"]])
        status[k] = c.getInteger([cv["status"]])[0]
        tw.setReal([tv["u"]], [u])
        out["y"][k], out["u"][k], out["u_ffw"][k], out["u_fb"][k], out["psi"][k] = y, u, uf, ub, psi
        out["y_true"][k] = tw.getReal([tv["y_true"]])[0]
        c.doStep(t, dt)
        tw.doStep(t, dt)
    for s in (c, tw):
        s.terminate()
        s.freeInstance()
    return out, status


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    from servofunnel.experiments.build import load_experiment
    from servofunnel.export.fmu import build_fmus

    cache = {}

    def get(name):
        if name not in cache:
            d = tmp_path_factory.mktemp("fmu_" + name)
            proc = subprocess.run(
                [sys.executable, "-m", "servofunnel.cli", "export", name, "--out", str(d), "--fmu"],
                capture_output=True,
                text=True,
            )
            assert proc.returncode == 0, proc.stderr
            run = tmp_path_factory.mktemp("run_" + name)
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "servofunnel.cli",
                    "run",
                    name,
                    "--out",
                    str(run),
                    "--no-figure",
                ],
                capture_output=True,
                text=True,
            )
            assert proc.returncode in (0, 1), proc.stderr
            import pandas as pd

            cache[name] = (
                d / "fmu" / "sfc_controller.fmu",
                d / "fmu" / "sfc_twin.fmu",
                pd.read_parquet(run / "timeseries.parquet"),
                load_experiment(name, []),
            )
            assert build_fmus  # the CLI is a thin face over it
        return cache[name]

    return get


@pytest.mark.parametrize("name", ["combined_P6_1kHz", "sampled_combined_P6_1kHz"])
def test_fmus_validate_and_reproduce_the_run(fmus, name):
    from fmpy.validation import validate_fmu

    ctrl, twin, run, exp = fmus(name)
    assert validate_fmu(str(ctrl)) == []
    assert validate_fmu(str(twin)) == []
    n = len(run)
    out, status = _master(ctrl, twin, 1.0 / exp.rate, n)
    assert np.all(status == 0)
    for key in ("u", "y", "y_true", "u_ffw", "u_fb", "psi"):
        ref = run[key].to_numpy()
        assert np.max(np.abs(out[key] - ref)) <= 1e-9, key
    # the measurements (and the true output) are the simulator's bit for bit
    assert np.array_equal(out["y"], run["y"].to_numpy())
    assert np.array_equal(out["y_true"], run["y_true"].to_numpy())


def test_controller_fmu_parameters_and_step_rules(fmus):
    """Parameters are set before initialisation; the step must be the sample period."""
    ctrl, twin, _, exp = fmus("combined_P6_1kHz")
    dt = 1.0 / exp.rate
    out, status = _master(ctrl, twin, dt, 200, params={"u_max": 0.15})
    assert np.max(np.abs(out["u"])) <= 0.15 and (status & 8).any()  # SATURATED
    c, cv, md = _slave(ctrl)
    assert md.coSimulation.canHandleVariableCommunicationStepSize is False
    assert float(md.defaultExperiment.stepSize) == dt
    c.instantiate()
    c.setupExperiment(startTime=0.0)
    c.enterInitializationMode()
    c.exitInitializationMode()
    from fmpy.fmi1 import FMICallException

    with pytest.raises(FMICallException):
        c.doStep(0.0, 2 * dt)  # not the sample period
    with pytest.raises(FMICallException):
        c.setReal([cv["funnel_c"]], [0.5])  # a fixed parameter after initialisation
    c.doStep(0.0, dt)
    c.freeInstance()


def test_bad_parameter_fails_initialisation(fmus):
    ctrl, _, _, _ = fmus("combined_P6_1kHz")
    c, cv, _ = _slave(ctrl)
    c.instantiate()
    c.setupExperiment(startTime=0.0)
    c.enterInitializationMode()
    c.setReal([cv["funnel_c"]], [-1.0])
    from fmpy.fmi1 import FMICallException

    with pytest.raises(FMICallException):
        c.exitInitializationMode()
    c.freeInstance()


def _slave3(path):
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Slave

    md = read_model_description(str(path))
    s = FMU3Slave(
        guid=md.guid,
        unzipDirectory=extract(str(path)),
        modelIdentifier=md.coSimulation.modelIdentifier,
        instanceName=md.coSimulation.modelIdentifier,
    )
    s.instantiate()
    s.enterInitializationMode(startTime=0.0)
    s.exitInitializationMode()
    return s, {v.name: v.valueReference for v in md.modelVariables}, md


def test_fmi3_fmus_validate_and_reproduce_the_run(fmus):
    """The FMI 3.0 builds of the same two FMUs, in an FMPy FMI 3.0 master loop."""
    from fmpy.validation import validate_fmu

    ctrl2, twin2, run, exp = fmus("combined_P6_1kHz")
    ctrl = ctrl2.with_name("sfc_controller_fmi3.fmu")
    twin = twin2.with_name("sfc_twin_fmi3.fmu")
    assert validate_fmu(str(ctrl)) == [] and validate_fmu(str(twin)) == []
    c, cv, md = _slave3(ctrl)
    tw, tv, _ = _slave3(twin)
    assert md.fmiVersion == "3.0"
    dt, n = 1.0 / exp.rate, len(run)
    u, y = np.zeros(n), np.zeros(n)
    for k in range(n):
        y[k] = tw.getFloat64([tv["y"]])[0]
        c.setFloat64([cv["y"]], [y[k]])
        u[k] = c.getFloat64([cv["u"]])[0]
        tw.setFloat64([tv["u"]], [u[k]])
        c.doStep(k * dt, dt)
        tw.doStep(k * dt, dt)
    assert c.getFloat64([cv["time"]])[0] == pytest.approx(n * dt)
    assert np.array_equal(y, run["y"].to_numpy())
    assert np.max(np.abs(u - run["u"].to_numpy())) <= 1e-9
    for s in (c, tw):
        s.terminate()
        s.freeInstance()
