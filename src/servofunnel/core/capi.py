"""C functions entered as Python builtin functions, without ``Python.h`` or an extension.

One job: :func:`builtin` wraps a C function written against :data:`PY_C` into a builtin
function object (``METH_FASTCALL``), made with CPython's stable C API through
:mod:`ctypes`. Calling it costs what calling ``len`` costs; a ctypes call converts each
argument and goes through libffi, several microseconds on a machine whose caches are cold
after each wait (the real-time loop: 5-6 us from the Python call to the C function's
first line at 1 kHz, against 1-1.5 us as a builtin). The C side declares ``PyObject`` as an
opaque type and receives the few C-API entry points it uses (:func:`init`), so it compiles
through :func:`servofunnel.core.kernels.compile_functions` like any kernel.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Any

__all__ = ["PY_C", "BoundStep", "bound_step", "builtin", "init"]

PY_C = """
/* The stable C API the builtins use (set by sf_py_init; no Python.h). */
typedef struct _object PyObject;
typedef long long (*sf_py_asll_fn)(PyObject*);
typedef PyObject* (*sf_py_fromll_fn)(long long);
typedef PyObject* (*sf_py_occurred_fn)(void);
typedef void* (*sf_py_asptr_fn)(PyObject*);
typedef void (*sf_py_seterr_fn)(PyObject*, const char*);
typedef PyObject* (*sf_py_bytes_fn)(const char*, long long);
typedef double (*sf_py_asdouble_fn)(PyObject*);
static sf_py_asll_fn sf_py_asll;
static sf_py_fromll_fn sf_py_fromll;
static sf_py_occurred_fn sf_py_occurred;
static sf_py_asptr_fn sf_py_asptr;
static sf_py_seterr_fn sf_py_seterr;
static sf_py_bytes_fn sf_py_bytes;
static PyObject* sf_py_typeerror;
static sf_py_asdouble_fn sf_py_asdouble;

void sf_py_init(void** f) {
  sf_py_asll = (sf_py_asll_fn)f[0];
  sf_py_fromll = (sf_py_fromll_fn)f[1];
  sf_py_occurred = (sf_py_occurred_fn)f[2];
  sf_py_asptr = (sf_py_asptr_fn)f[3];
  sf_py_seterr = (sf_py_seterr_fn)f[4];
  sf_py_bytes = (sf_py_bytes_fn)f[5];
  sf_py_typeerror = (PyObject*)f[6];
  sf_py_asdouble = (sf_py_asdouble_fn)f[7];
}

/* The n integer arguments into a; 0 (a TypeError or OverflowError set) if they are not. */
static int sf_py_ints(PyObject* const* args, long long nargs, int n, long long* a,
                      const char* usage) {
  int i;
  if (nargs != n) {
    sf_py_seterr(sf_py_typeerror, usage);
    return 0;
  }
  for (i = 0; i < n; ++i) {
    a[i] = sf_py_asll(args[i]);
    if (a[i] == -1 && sf_py_occurred()) return 0;
  }
  return 1;
}
"""
"""C to put before the builtins' code: ``sf_py_init``, ``sf_py_ints`` and the entry points
``sf_py_fromll`` (a new int), ``sf_py_bytes`` (new bytes), ``sf_py_asptr`` (an int's
address), ``sf_py_asdouble`` (a float's value)."""

_BOUND_C = """
/* step(t) -> int for a C step int f(void* ctx, double t): self is the address of the pair. */
typedef int (*sf_ctx_double_fn)(void*, double);
typedef struct { sf_ctx_double_fn fn; void* ctx; } sf_bound_step;
PyObject* sf_bound_step_py(PyObject* self, PyObject* const* args, long long nargs) {
  sf_bound_step* b = (sf_bound_step*)sf_py_asptr(self);
  double t;
  if (nargs != 1) {
    sf_py_seterr(sf_py_typeerror, "step(t) takes exactly one argument, the time");
    return 0;
  }
  t = sf_py_asdouble(args[0]);
  if (t == -1.0 && sf_py_occurred()) return 0;
  return sf_py_fromll((long long)b->fn(b->ctx, t));
}
"""

_ENTRY = (
    "PyLong_AsLongLong",
    "PyLong_FromLongLong",
    "PyErr_Occurred",
    "PyLong_AsVoidPtr",
    "PyErr_SetString",
    "PyBytes_FromStringAndSize",
)
_METH_FASTCALL = 0x0080


class _MethodDef(ctypes.Structure):
    """CPython's ``PyMethodDef`` (stable ABI)."""

    _fields_ = [
        ("ml_name", ctypes.c_char_p),
        ("ml_meth", ctypes.c_void_p),
        ("ml_flags", ctypes.c_int),
        ("ml_doc", ctypes.c_char_p),
    ]


_DEFS: dict[tuple[str, int], _MethodDef] = {}


def init(lib: Any) -> bool:
    """Give a compiled library (built with :data:`PY_C`) the C-API entry points it uses.

    Parameters
    ----------
    lib : ctypes.CDLL
        The library.

    Returns
    -------
    bool
        False if this interpreter has no such C API (then use ctypes calls).
    """
    if ctypes.sizeof(ctypes.c_ssize_t) != ctypes.sizeof(ctypes.c_longlong):
        return False  # pragma: no cover - the C side takes Py_ssize_t as long long
    try:
        api = ctypes.pythonapi
        vp = ctypes.c_void_p
        f = [ctypes.cast(getattr(api, name), vp).value for name in _ENTRY]
        f.append(vp.in_dll(api, "PyExc_TypeError").value)
        f.append(ctypes.cast(api.PyFloat_AsDouble, vp).value)
        table = (vp * len(f))(*f)
        lib.sf_py_init.restype = None
        lib.sf_py_init.argtypes = [vp]
        lib.sf_py_init(table)
    except (AttributeError, ValueError):  # pragma: no cover - not CPython
        return False
    return True


def builtin(lib: Any, symbol: str, state: int, keep: list) -> Any:
    """The C function ``symbol`` of ``lib`` as a builtin function whose ``self`` is the int
    ``state`` (``sf_py_asptr(self)`` in C gives the address back).

    Parameters
    ----------
    lib : ctypes.CDLL
        A library :func:`init` was given.
    symbol : str
        ``PyObject* symbol(PyObject* self, PyObject* const* args, long long nargs)``.
    state : int
        An address, e.g. of the C state the function works on.
    keep : list
        Gets the method definition the function object points to (the module also keeps
        every definition for the process: a function object reads its definition until it
        is freed, also when ``keep`` is gone first).

    Returns
    -------
    builtin_function_or_method
    """
    new = ctypes.pythonapi.PyCFunction_NewEx
    new.restype = ctypes.py_object
    new.argtypes = [ctypes.c_void_p, ctypes.py_object, ctypes.py_object]
    entry = ctypes.cast(getattr(lib, symbol), ctypes.c_void_p).value
    # A function object reads its method definition until it is freed (its dealloc reads
    # the flags), so a definition must outlive every function made from it: one per C
    # entry point, kept for the process (a definition holds no state; ``self`` does).
    md = _DEFS.get((symbol, entry))
    if md is None:
        md = _DEFS[(symbol, entry)] = _MethodDef(symbol.encode(), entry, _METH_FASTCALL, None)
    keep.append(md)
    return new(ctypes.addressof(md), int(state), None)


class BoundStep(ctypes.Structure):
    """The pair a :func:`bound_step` builtin calls: a C step and its context."""

    _fields_ = [("fn", ctypes.c_void_p), ("ctx", ctypes.c_void_p)]


@functools.cache
def _bound_library() -> Any:
    """The compiled trampoline (:data:`_BOUND_C`), or None (no compiler or no C API)."""
    from servofunnel.core.kernels import backend, compile_functions

    if backend() != "c":
        return None
    lib = compile_functions([], PY_C + _BOUND_C).lib
    return lib if lib is not None and init(lib) else None


def bound_step(fn: int, ctx: int) -> tuple[Any, list] | None:
    """``fn(ctx, t)`` as a builtin function of ``t`` (a compiled step called from Python).

    A ctypes call converts its arguments and goes through libffi (about 0.6 us for a
    controller's step on the development VM); the builtin costs about 0.26 us.

    Parameters
    ----------
    fn : int
        Address of ``int fn(void* ctx, double t)``.
    ctx : int
        Its first argument.

    Returns
    -------
    tuple of (builtin_function_or_method, list) or None
        The function of ``t`` returning ``fn``'s int, and the objects it points to (keep
        them as long as the function); None where it cannot be made (then call ``fn``
        through ctypes).
    """
    lib = _bound_library()
    if lib is None:
        return None
    pair = BoundStep(fn, ctx)
    keep: list = [pair]
    return builtin(lib, "sf_bound_step_py", ctypes.addressof(pair), keep), keep
