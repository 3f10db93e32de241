"""Compiled kernels: CasADi functions turned into C and called through ctypes.

Every hot path of servofunnel (the feedforward's Newton step, the funnel law, the
sampled-data simulation) is a CasADi function derived from the one symbolic model.
Calling a CasADi ``Function`` from Python costs about 10-40 us per call; calling the
same function generated as C and loaded with :mod:`ctypes` costs well under 1 us.
This module does that translation once per distinct function (a content hash of the
generated source names the shared library in a cache directory) and wraps it in a
:class:`Kernel` with preallocated, dense input and output buffers.

Where no C compiler exists (or ``SERVOFUNNEL_BACKEND=casadi`` is set) the same
:class:`Kernel` interface falls back to CasADi's virtual machine: slower, identical
results up to rounding.

Environment variables
---------------------
``SERVOFUNNEL_CACHE``
    Directory for generated sources and shared libraries (default
    ``~/.cache/servofunnel``).
``SERVOFUNNEL_BACKEND``
    ``c`` (default when a compiler is found) or ``casadi``.
``CC``
    C compiler (default ``cc``, then ``gcc``).
``SERVOFUNNEL_CFLAGS``
    Optimisation flags (default ``-O2``).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = [
    "CompileError",
    "Kernel",
    "KernelLibrary",
    "backend",
    "cache_dir",
    "compile_functions",
    "dense_function",
]

_D = ctypes.POINTER(ctypes.c_double)
_lock = threading.Lock()
_loaded: dict[str, ctypes.CDLL] = {}


class CompileError(RuntimeError):
    """Raised when generated C code fails to compile."""


def cache_dir() -> Path:
    """Return the directory where generated kernels are cached."""
    d = Path(os.environ.get("SERVOFUNNEL_CACHE", Path.home() / ".cache" / "servofunnel"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _compiler() -> str | None:
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("cc") or shutil.which("gcc")


def backend() -> str:
    """Return the active backend: ``"c"`` or ``"casadi"``."""
    want = os.environ.get("SERVOFUNNEL_BACKEND", "").strip().lower()
    if want == "casadi":
        return "casadi"
    if want not in ("", "c"):
        raise ValueError(f"SERVOFUNNEL_BACKEND must be 'c' or 'casadi', got {want!r}")
    return "c" if _compiler() else "casadi"


def dense_function(fn: ca.Function) -> ca.Function:
    """Return ``fn`` with every input and output dense (column-major buffers).

    Generated C code writes sparse outputs in compressed form; the kernels here always
    exchange dense column-major arrays, so sparsity is removed once, symbolically.

    Parameters
    ----------
    fn : casadi.Function
        An SX or MX function; returned unchanged when all its inputs and outputs are
        already dense, otherwise rebuilt with the same name, input and output names.
    """
    if all(fn.sparsity_out(i).is_dense() for i in range(fn.n_out())) and all(
        fn.sparsity_in(i).is_dense() for i in range(fn.n_in())
    ):
        return fn
    ins = [ca.SX.sym(fn.name_in(i), fn.size1_in(i), fn.size2_in(i)) for i in range(fn.n_in())]
    if not fn.is_a("SXFunction"):
        ins = [ca.MX.sym(fn.name_in(i), fn.size1_in(i), fn.size2_in(i)) for i in range(fn.n_in())]
    outs = fn.call(ins)
    return ca.Function(
        fn.name(),
        ins,
        [ca.densify(o) for o in outs],
        fn.name_in(),
        fn.name_out(),
    )


class Kernel:
    """One compiled function with preallocated dense input and output buffers.

    Parameters
    ----------
    fn : casadi.Function
        The (dense) function; kept for its signature and as the fallback evaluator.
    lib : ctypes.CDLL or None
        Shared library holding ``fn`` as generated C, or ``None`` for the CasADi VM.

    Notes
    -----
    ``inputs[i]`` and ``outputs[i]`` are numpy arrays in the function's column-major
    layout, shaped ``(size2, size1)`` so that ``outputs[i][j]`` is column ``j``. Write
    the inputs in place and call :meth:`run`; no allocation happens per call.
    """

    def __init__(self, fn: ca.Function, lib: ctypes.CDLL | None):
        self.function = fn
        self.name = fn.name()
        self.inputs = [np.zeros((fn.size2_in(i), fn.size1_in(i))) for i in range(fn.n_in())]
        self.outputs = [np.zeros((fn.size2_out(i), fn.size1_out(i))) for i in range(fn.n_out())]
        self.input_names = list(fn.name_in())
        self.output_names = list(fn.name_out())
        self.compiled = lib is not None
        if lib is None:
            self._run = self._run_vm
            return
        c_fn = getattr(lib, self.name)
        c_fn.restype = ctypes.c_int
        c_fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        work = getattr(lib, self.name + "_work")
        sz = [ctypes.c_longlong() for _ in range(4)]
        work.restype = ctypes.c_int
        work(*[ctypes.byref(s) for s in sz])
        n_arg, n_res, n_iw, n_w = (max(1, s.value) for s in sz)
        self._arg = (_D * n_arg)(*[a.ctypes.data_as(_D) for a in self.inputs])
        self._res = (_D * n_res)(*[a.ctypes.data_as(_D) for a in self.outputs])
        self._iw = (ctypes.c_longlong * n_iw)()
        self._w = (ctypes.c_double * n_w)()
        self._c_fn = c_fn
        self._args = (
            ctypes.addressof(self._arg),
            ctypes.addressof(self._res),
            ctypes.addressof(self._iw),
            ctypes.addressof(self._w),
            0,
        )
        self._run = self._run_c

    def _run_c(self) -> None:
        if self._c_fn(*self._args) != 0:
            raise RuntimeError(f"kernel {self.name} returned an error")

    def _run_vm(self) -> None:
        args = [a.T for a in self.inputs]
        res = self.function.call(args)
        for out, r in zip(self.outputs, res, strict=True):
            out[...] = np.asarray(r, dtype=float).T

    def run(self) -> None:
        """Evaluate with the current contents of :attr:`inputs`."""
        self._run()

    def __call__(self, *args: np.ndarray | float) -> list[np.ndarray]:
        """Copy ``args`` into the input buffers, evaluate, return the output buffers.

        The returned arrays are the kernel's own buffers (overwritten by the next call),
        squeezed to 1-D where the output is a vector.
        """
        if len(args) != len(self.inputs):
            raise TypeError(f"{self.name} takes {len(self.inputs)} inputs, got {len(args)}")
        for buf, a in zip(self.inputs, args, strict=True):
            buf.reshape(-1)[...] = np.asarray(a, dtype=float).reshape(-1, order="F")
        self._run()
        return [o.reshape(-1) if o.shape[0] == 1 else o for o in self.outputs]


class KernelLibrary:
    """A set of functions compiled into one shared library (or held for the VM).

    Usually built by :func:`compile_functions`.

    Parameters
    ----------
    functions : sequence of casadi.Function
        The (dense) functions in the library, looked up by their ``name()``.
    lib : ctypes.CDLL or None
        The loaded shared library holding them as generated C, or ``None`` when they
        are evaluated by the CasADi VM.
    path : pathlib.Path or None
        Location of the shared library file (in the kernel cache), or ``None`` for the
        VM backend.
    """

    def __init__(
        self, functions: Sequence[ca.Function], lib: ctypes.CDLL | None, path: Path | None
    ):
        self.functions = {f.name(): f for f in functions}
        self.lib = lib
        self.path = path

    def kernel(self, name: str) -> Kernel:
        """Return a new :class:`Kernel` (own buffers) for the function ``name``.

        Parameters
        ----------
        name : str
            Name of one of the library's functions (``casadi.Function.name()``); an
            unknown name raises ``KeyError``.
        """
        return Kernel(self.functions[name], self.lib)

    def symbol(self, name: str):
        """Return a raw ctypes symbol from the library (for extra C code).

        Parameters
        ----------
        name : str
            C symbol name: a generated CasADi function (``NAME``, ``NAME_work``, ...)
            or a function defined in the ``extra_c`` passed to
            :func:`compile_functions`. An unknown name raises ``AttributeError``.

        Raises
        ------
        RuntimeError
            If the library runs on the CasADi VM backend (no compiled library).
        """
        if self.lib is None:
            raise RuntimeError("no compiled library (CasADi VM backend)")
        return getattr(self.lib, name)


def _generate(functions: Sequence[ca.Function], extra_c: str) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            cg = ca.CodeGenerator(
                "kernel.c",
                {"with_header": False, "casadi_real": "double", "casadi_int": "long long int"},
            )
            for f in functions:
                cg.add(f)
            cg.generate()
            src = Path(tmp, "kernel.c").read_text()
        finally:
            os.chdir(cwd)
    return src + "\n" + extra_c


def compile_functions(
    functions: Sequence[ca.Function],
    extra_c: str = "",
    *,
    require_c: bool = False,
) -> KernelLibrary:
    """Generate C for ``functions`` (plus ``extra_c``), compile, load, and cache.

    Parameters
    ----------
    functions : sequence of casadi.Function
        Functions to generate; outputs are densified first.
    extra_c : str
        Hand-written C appended to the same translation unit; it may call the
        generated functions by name (e.g. a Newton driver calling residual and
        Jacobian kernels).
    require_c : bool
        If true, raise :class:`CompileError` instead of falling back to the VM.

    Returns
    -------
    KernelLibrary
    """
    functions = [dense_function(f) for f in functions]
    if backend() == "casadi":
        if require_c:
            raise CompileError(
                "a C compiler is required (none found or SERVOFUNNEL_BACKEND=casadi)"
            )
        return KernelLibrary(functions, None, None)
    src = _generate(functions, extra_c)
    cflags = os.environ.get("SERVOFUNNEL_CFLAGS", "-O2").split()
    key = hashlib.sha256((src + " ".join(cflags)).encode()).hexdigest()[:20]
    with _lock:
        if key in _loaded:
            return KernelLibrary(functions, _loaded[key], cache_dir() / f"k_{key}.so")
        so = cache_dir() / f"k_{key}.so"
        if not so.exists():
            c_file = cache_dir() / f"k_{key}.c"
            c_file.write_text(src)
            fd, tmp_so = tempfile.mkstemp(suffix=".so", dir=cache_dir())
            os.close(fd)
            cmd = [_compiler(), *cflags, "-shared", "-fPIC", "-o", tmp_so, str(c_file), "-lm"]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                os.unlink(tmp_so)
                raise CompileError(
                    f"C compilation failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}"
                )
            os.replace(tmp_so, so)  # atomic: another process sees all or nothing
        lib = ctypes.CDLL(str(so))
        _loaded[key] = lib
    return KernelLibrary(functions, lib, so)
