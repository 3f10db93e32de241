"""The exported C controller against the Python controller, and its build.

Every command of the C step equals the Python controller's (the test asserts bit-for-bit
equality, which implies the required 1e-12) over the measurements of full simulated runs:
combined P_fb6 + P_ffw5 at 1 kHz (online feedforward) and at 2 kHz (the shipped lookup
table, and the online solver at 2 kHz), the sampled-data funnel combined at 1 kHz, and the
relative-degree-2 angle controller with its observer (projected feedforward formulation),
and feedback only (P_fb6) and feedforward only (P_ffw5).
"""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from servofunnel.export import ExportError, export_controller
from servofunnel.export.native import ExportedController
from tests.export.export_helpers import needs_cc, replay_python

pytestmark = needs_cc

RUNS = [
    ("combined_P6_1kHz",),
    ("combined_P6_2kHz",),  # feedforward from the lookup table
    ("combined_P6_2kHz", "controller.feedforward.mode=online"),
    ("sampled_combined_P6_1kHz",),
    ("angle_rd2_1kHz",),
    ("fb_P6_1kHz",),  # feedback only
    ("ffw_P5_1kHz",),  # feedforward only
]


@pytest.mark.parametrize("run", RUNS, ids=["-".join(r) for r in RUNS])
def test_replay_equals_python_controller(exported, run):
    ex = exported(*run)
    Y = ex.measurements()
    u_py, logs_py = replay_python(ex.python_controller(), ex.dt, Y)
    c = ExportedController(ex.directory, ex.library)
    u_c, logs_c = replay_python(c, ex.dt, Y)
    assert len(Y) == round(ex.exp.duration * ex.exp.rate) + 1 or ex.result.status != "ok"
    assert np.max(np.abs(u_c - u_py)) <= 1e-12
    assert np.array_equal(u_c, u_py)  # bit for bit
    for key, v in logs_py.items():
        assert np.array_equal(logs_c[key], v, equal_nan=True), key
    # and the run's own commands (compiled simulation, reference from numpy): rounding only
    u_sim = np.asarray(ex.result["u"], dtype=float).reshape(u_py.shape)
    assert np.max(np.abs(u_sim - u_c)) < 1e-12


def test_two_contexts_in_one_process(exported):
    """Two controllers (different funnel) stepped interleaved = each one run alone."""
    ex = exported("combined_P6_1kHz")
    Y = ex.measurements()[:3000]
    a = ExportedController(ex.directory, ex.library)
    b = ExportedController(ex.directory, ex.library, params={"funnel_c": 0.5, "f_act": 0.1})
    ua, _ = replay_python(ExportedController(ex.directory, ex.library), ex.dt, Y)
    ub, _ = replay_python(
        ExportedController(ex.directory, ex.library, params={"funnel_c": 0.5, "f_act": 0.1}),
        ex.dt,
        Y,
    )
    a.reset(0.0, ex.dt)
    b.reset(0.0, ex.dt)
    for k in range(len(Y)):
        assert np.array_equal(a.step(k * ex.dt, Y[k]), ua[k])
        assert np.array_equal(b.step(k * ex.dt, Y[k]), ub[k])
    assert not np.array_equal(ua, ub)


def test_parameters_at_init_equal_a_rebuilt_python_controller(exported):
    """f_act, f_fric and the funnel's s, q, c set at init = the Python controller built so."""
    ex = exported("combined_P6_1kHz")
    Y = ex.measurements()[:4000]
    c = ExportedController(
        ex.directory,
        ex.library,
        params={"f_act": 0.09, "f_fric": 0.12, "funnel_s": 4.0, "funnel_q": 0.5, "funnel_c": 0.4},
    )
    from servofunnel.experiments.build import build_controller, load_experiment

    exp = load_experiment(
        "combined_P6_1kHz",
        [
            "controller.feedforward.f_act=0.09",
            "controller.feedforward.f_fric=0.12",
            "controller.feedback.funnel.s=4.0",
            "controller.feedback.funnel.q=0.5",
            "controller.feedback.funnel.c=0.4",
        ],
    )
    u_py, _ = replay_python(build_controller(exp.config), ex.dt, Y)
    u_c, _ = replay_python(c, ex.dt, Y)
    assert np.array_equal(u_c, u_py)
    u_default, _ = replay_python(ExportedController(ex.directory, ex.library), ex.dt, Y)
    assert not np.array_equal(u_default, u_py)


def test_skipped_samples_are_caught_up(exported):
    """A sample that never arrives: the feedforward advances over it (as the rt loop does)."""
    ex = exported("combined_P6_1kHz")
    Y = ex.measurements()
    dt = ex.dt
    py = ex.python_controller()
    py.reset(0.0, dt)
    c = ExportedController(ex.directory, ex.library)
    c.reset(0.0, dt)
    for k in range(200):
        if k % 7 == 3:  # skipped: only the Python feedforward is advanced
            py.feedforward.step()
            continue
        assert np.array_equal(c.step(k * dt, Y[k]), py.step(k * dt, Y[k])), k
    with pytest.raises(ValueError, match="not on the sampling grid"):
        c.step(150 * dt, Y[150])  # backwards
    with pytest.raises(ValueError, match="not on the sampling grid"):
        c.step(300.5 * dt, Y[300])


def test_init_rejects_bad_parameters(exported):
    ex = exported("combined_P6_1kHz")
    for field, value in (
        ("funnel_c", 0.0),
        ("funnel_s", -1.0),
        ("u_max", -2.0),
        ("f_act", float("nan")),
        ("tol", 0.0),
        ("max_iter", 0),
    ):
        with pytest.raises(ExportError, match=f"init: {field}: must be"):
            ExportedController(ex.directory, ex.library, params={field: value})
    with pytest.raises(ExportError, match="on_fault: must be one of hold, zero, stop"):
        ExportedController(ex.directory, ex.library, params={"on_fault": "explode"})


def test_unexportable_parts_are_refused():
    from servofunnel.experiments.build import build_controller, load_experiment

    exp = load_experiment("learning_ffw1_1kHz", [])
    with pytest.raises(ExportError, match="only TwoDOFController"):
        export_controller(build_controller(exp.config), "/nonexistent/never-written")
    exp = load_experiment("combined_P6_1kHz", [])
    with pytest.raises(ExportError, match="--prefix"):
        export_controller(build_controller(exp.config), "/nonexistent/x", prefix="9bad")
    # the held-input feedforward has no C step online (not "no symbolic reference")
    online_held = ["controller.feedforward.mode=online", "controller.feedforward.method=held"]
    exp = load_experiment("combined_P6_1kHz", online_held)
    with pytest.raises(ExportError, match=r"HeldInputFeedforward solved online.*as a table"):
        export_controller(build_controller(exp.config), "/nonexistent/x")


def _make(directory, *args):
    return subprocess.run(["make", "-s", *args], cwd=directory, capture_output=True, text=True)


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
@pytest.mark.parametrize("lang", ["c99", "c++11"])
def test_makefile_builds_strictly_and_replay_writes_the_commands(exported, tmp_path, lang):
    ex = exported("combined_P6_1kHz")
    d = tmp_path / "pkg"
    shutil.copytree(ex.directory, d, ignore=shutil.ignore_patterns("*.so", "*.o", "*.a"))
    args = [] if lang == "c99" else ["CC=" + (shutil.which("g++") or "c++"), "CSTD=-std=c++11"]
    if lang != "c99" and shutil.which("g++") is None and shutil.which("c++") is None:
        pytest.skip("no C++ compiler")
    proc = _make(d, *args)
    assert proc.returncode == 0, proc.stderr
    assert "-Werror" in (d / "Makefile").read_text() and "-pedantic" in (d / "Makefile").read_text()
    for f in ("libsfc.a", "libsfc.so", "replay"):
        assert (d / f).exists(), f
    Y = ex.measurements()
    t = ex.result.t
    rows = "\n".join(f"{float(t[k])!r},{float(Y[k, 0])!r}" for k in range(len(t)))
    (d / "in.csv").write_text("t,y\n" + rows + "\n")
    proc = subprocess.run(["./replay", "in.csv", "out.csv"], cwd=d, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    out = np.genfromtxt(d / "out.csv", delimiter=",", names=True)
    u_py, _ = replay_python(ex.python_controller(), ex.dt, Y)
    assert np.array_equal(out["u"], u_py[:, 0])
    assert np.all(out["status"] == 0)
    # a bad row is reported with its number, exit 1
    (d / "bad.csv").write_text("t,y\n0.0,0.0\n0.001,abc\n")
    proc = subprocess.run(["./replay", "bad.csv", "o.csv"], cwd=d, capture_output=True, text=True)
    assert proc.returncode == 1 and "row 3" in proc.stderr


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake is not installed")
def test_cmake_builds_static_and_shared(exported, tmp_path):
    ex = exported("combined_P6_1kHz")
    src = tmp_path / "src"
    shutil.copytree(ex.directory, src, ignore=shutil.ignore_patterns("*.so", "*.o", "*.a"))
    build = tmp_path / "build"
    for cmd in (["cmake", "-S", str(src), "-B", str(build)], ["cmake", "--build", str(build)]):
        proc = subprocess.run(cmd, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (build / "libsfc.a").exists() and (build / "libsfc.so").exists()
    assert (build / "replay").exists()


@pytest.mark.skipif(shutil.which("size") is None, reason="binutils' size is not installed")
@pytest.mark.parametrize("run", [("combined_P6_1kHz",), ("angle_rd2_1kHz",), ("combined_P6_2kHz",)])
def test_no_writable_static_storage(exported, tmp_path, run):
    """No globals: the objects have empty .data and .bss (all state is in the context)."""
    ex = exported(*run)
    for src in ("sfc.c", "sfc_kernels.c"):
        obj = tmp_path / (src + ".o")
        subprocess.run(
            ["cc", "-std=c99", "-O2", "-c", str(ex.directory / src), "-o", str(obj)], check=True
        )
        sections = {}
        for line in subprocess.run(
            ["size", "-A", str(obj)], capture_output=True, text=True, check=True
        ).stdout.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0].startswith("."):
                sections[parts[0]] = int(parts[1])
        writable = {k: v for k, v in sections.items() if k.startswith((".data", ".bss")) and v}
        writable.pop(".data.rel.ro.local", None)  # read-only after relocation (name tables)
        writable.pop(".data.rel.ro", None)
        assert writable == {}, (src, writable)


def test_two_prefixes_link_into_one_program(exported, tmp_path):
    """Two exported controllers (prefixes p1, p2) in one C program: no symbol clashes, and
    each gives the commands of its own Python controller."""
    a = exported("combined_P6_1kHz", prefix="p1")
    b = exported("sampled_combined_P6_1kHz", prefix="p2")
    main = tmp_path / "both.c"
    main.write_text(
        """
#include <stdio.h>
#include "p1.h"
#include "p2.h"
int main(void)
{
    p1_params pa; p1_ctx ca; p1_out oa;
    p2_params pb; p2_ctx cb; p2_out ob;
    double y;
    long k;
    p1_default_params(&pa);
    p2_default_params(&pb);
    if (p1_init(&ca, &pa) < 0 || p2_init(&cb, &pb) < 0) return 1;
    while (scanf("%ld %lf", &k, &y) == 2) {
        if (p1_step(&ca, (double)k * P1_DT, &y, &oa) < 0) return 2;
        if (p2_step(&cb, (double)k * P2_DT, &y, &ob) < 0) return 3;
        printf("%.17g %.17g\\n", oa.u[0], ob.u[0]);
    }
    return 0;
}
"""
    )
    exe = tmp_path / "both"
    srcs = [
        str(d / f)
        for d, p in ((a.directory, "p1"), (b.directory, "p2"))
        for f in (f"{p}.c", f"{p}_kernels.c")
    ]
    cmd = [
        "cc",
        "-std=c99",
        "-Wall",
        "-Wextra",
        "-pedantic",
        "-Werror",
        "-O2",
        f"-I{a.directory}",
        f"-I{b.directory}",
        "-o",
        str(exe),
        str(main),
        *srcs,
        "-lm",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    Y = a.measurements()[:2000, 0]
    inp = "".join(f"{k} {float(v)!r}\n" for k, v in enumerate(Y))
    proc = subprocess.run([str(exe)], input=inp, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    got = np.array([[float(x) for x in line.split()] for line in proc.stdout.splitlines()])
    u1, _ = replay_python(a.python_controller(), a.dt, Y[:, None])
    u2, _ = replay_python(b.python_controller(), b.dt, Y[:, None])
    assert np.array_equal(got[:, 0], u1[:, 0]) and np.array_equal(got[:, 1], u2[:, 0])
