"""Compiled steps called as builtin functions (``core/capi.py``) equal their ctypes calls."""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

from servofunnel.core import capi
from servofunnel.core.kernels import backend

pytestmark = pytest.mark.skipif(backend() != "c", reason="needs a C compiler")


def _controller():
    from servofunnel.experiments.build import build_controller, load_experiment

    exp = load_experiment("combined_P6_2kHz", ["controller.feedforward.mode=online"])
    ctrl = build_controller(exp.config)
    ctrl.reset()
    return ctrl, 1.0 / exp.rate


def test_controller_step_is_a_builtin_and_equals_the_ctypes_call():
    a, dt = _controller()
    b, _ = _controller()
    assert type(a._fast).__name__ == "builtin_function_or_method"
    b._fast = b._fast_c  # the same compiled step through ctypes
    rng = np.random.default_rng(3)
    for k in range(2000):
        y = np.array([0.05 * np.sin(3 * k * dt) + 1e-3 * rng.standard_normal()])
        assert np.array_equal(a.step(k * dt, y), b.step(k * dt, y)), k
    assert np.array_equal(a._x, b._x)
    # the raw addresses for C callers are those of the ctypes step
    fn, ctx, _, _ = a.c_step()
    assert fn == ctypes.cast(a._fast_c.func, ctypes.c_void_p).value
    assert ctx == int(a._fast_c.args[0])


def test_bound_step_arguments():
    a, _ = _controller()
    with pytest.raises(TypeError, match="exactly one argument"):
        a._fast()
    with pytest.raises(TypeError):
        a._fast("0.0")
    assert a._fast(0.0) == 0  # a nominal first step: no flags


def test_without_the_builtin_the_ctypes_step_is_used(monkeypatch):
    monkeypatch.setattr(capi, "bound_step", lambda fn, ctx: None)
    a, _ = _controller()
    assert a._fast is a._fast_c
    assert a.step(0.0, np.zeros(1)).shape == (1,)


UAF = """
import ctypes
from servofunnel.core import capi
from servofunnel.core.kernels import compile_functions
lib = compile_functions([], capi.PY_C + '''
PyObject* sf_test_py(PyObject* self, PyObject* const* args, long long nargs) {
  return sf_py_fromll(nargs);
}
''').lib
assert capi.init(lib)
for i in range(2000):
    keep = []
    f = capi.builtin(lib, "sf_test_py", 0, keep)
    assert f(1, 2) == 2
    keep.clear()  # the caller's list goes first (as when a new run replaced it)
    junk = [(ctypes.c_int * 8)(*([0x0200] * 8)) for _ in range(4)]  # reuse freed memory
    del f, junk
print("ok")
"""


def test_a_builtin_outliving_its_callers_list_is_freed_safely(tmp_path):
    """A function object reads its method definition when it is freed: the definition
    must outlive it (before the fix this crashed with SIGSEGV, in the conformance kit's
    second welcome of a run)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", UAF], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", (proc.returncode, proc.stderr)
