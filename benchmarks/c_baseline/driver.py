"""Compile and run ``bench_loop.c``: the torsional bench loop written by hand in C.

:func:`run_c` takes the same bench values, controller tuning, feedforward (as the table
the simulator uses) and noise (the simulator's random numbers for a seed) and returns the
controller input ``u`` and the measured output ``y`` per sample, to compare with
:class:`~servofunnel.sim.simulator.Simulator` (``tests/sim/test_c_baseline.py``) and to
time against it (``benchmarks/bench_sim.py``). The library is compiled at run time with
the kernel flags (:func:`servofunnel.core.kernels.cflags`) into a temporary directory.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from servofunnel.core.feedforward.table import feedforward_on_grid
from servofunnel.core.kernels import cflags

SOURCE = Path(__file__).with_name("bench_loop.c")
_D = ctypes.POINTER(ctypes.c_double)


class Par(ctypes.Structure):
    """``bl_par`` of ``bench_loop.c`` (field order and types must match)."""

    _fields_ = [
        (name, ctypes.c_double)
        for name in (
            "I1", "I2", "k", "d", "Fc", "Fs", "viscous", "gain", "sat", "T", "cpr", "fc",
            "sd", "f_act", "f_fric", "max_gain", "sign", "dt",
        )
    ] + [("ns", ctypes.c_longlong)]  # fmt: skip


def compile_loop(flags: list[str] | None = None):
    """Compile ``bench_loop.c`` (default: the kernels' flags); return its ``bl_run``."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("no C compiler (cc or gcc) found")
    tmp = Path(tempfile.mkdtemp(prefix="sf_c_baseline_"))
    so = tmp / "bench_loop.so"
    cmd = [cc, *(cflags() if flags is None else flags), "-shared", "-fPIC", str(SOURCE)]
    try:
        subprocess.run([*cmd, "-o", str(so), "-lm"], check=True, capture_output=True)
        lib = ctypes.CDLL(str(so))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # the loaded library stays mapped
    fn = lib.bl_run
    fn.restype = ctypes.c_longlong
    fn.argtypes = [ctypes.POINTER(Par), ctypes.c_longlong, _D, _D, _D, _D, _D, _D]
    fn._keep = lib  # type: ignore[attr-defined]
    return fn


def parameters(bench, ctrl, rate: float) -> Par:
    """The loop's parameters from a ``torsional_bench()`` and a TwoDOFController.

    Raises
    ------
    ValueError
        For a bench or controller the hand-written loop does not cover.
    """
    v = {k: d["value"] for k, d in bench.description.items()}
    need = {"sensor": "encoder", "filter": "first_order", "method": "rk4", "delay": 1}
    for key, want in need.items():
        if v.get(key) != want:
            raise ValueError(f"c_baseline covers {key} = {want!r} only, got {v.get(key)!r}")
    if v["Fs"] != v["Fc"] or v["lag"] is None or v["saturation"] is None:
        raise ValueError("c_baseline covers Fs == Fc, a first-order lag and a saturation")
    fb = ctrl.feedback
    return Par(
        I1=v["I1"], I2=v["I2"], k=v["k"], d=v["d"], Fc=v["Fc"], Fs=v["Fs"],
        viscous=v["viscous"], gain=v["gain"], sat=v["saturation"], T=v["lag"],
        cpr=v["counts_per_rev"], fc=v["cutoff_hz"], sd=v["noise_std"], f_act=ctrl.f_act,
        f_fric=ctrl.f_fric, max_gain=fb.max_gain, sign=float(fb.sign), dt=1.0 / rate,
        ns=int(v["substeps"]),
    )  # fmt: skip


def exogenous(ctrl, rate: float, duration: float, seed: int) -> dict[str, np.ndarray]:
    """``y_ref``, ``psi``, ``u_ffw`` and the sensor noise on the simulator's grid."""
    N = round(duration * rate) + 1
    t = np.arange(N) / rate
    u, _ = feedforward_on_grid(ctrl.feedforward, t, 1)
    fb = ctrl.feedback
    return {
        "t": t,
        "y_ref": np.ascontiguousarray(np.asarray(fb.reference(t), dtype=float).reshape(N)),
        "psi": np.ascontiguousarray(np.asarray(fb.funnel(t), dtype=float).reshape(N)),
        "u_ffw": np.ascontiguousarray(u.reshape(N)),
        "noise": np.random.default_rng(seed).standard_normal((N, 1)).reshape(N),
    }


def run_c(fn, par: Par, exo: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Run the loop; return ``(u, y)`` over the samples done (as the simulator stops)."""
    N = exo["t"].size
    u, y = np.empty(N), np.empty(N)

    def ptr(a):
        return a.ctypes.data_as(_D)

    k = fn(
        ctypes.byref(par), N, ptr(exo["y_ref"]), ptr(exo["psi"]), ptr(exo["u_ffw"]),
        ptr(exo["noise"]), ptr(u), ptr(y),
    )  # fmt: skip
    if k < 0:
        raise RuntimeError("c_baseline: the plant state became non-finite")
    return u[:k], y[:k]
