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
    Optimisation flags (default ``-O2 -fno-semantic-interposition -fno-tree-vectorize``,
    see :func:`cflags`).
``SERVOFUNNEL_CACHE_MAX_MB``, ``SERVOFUNNEL_CACHE_MAX_AGE_DAYS``
    Bounds of the cache (default 512 MiB, 30 days), applied by :func:`prune_cache` after
    every compilation of a new kernel.

Cache
-----
A library is named by :func:`cache_key`: a hash of the generated source, the compiler's
path and ``--version`` line, and the flags. Sources and libraries are written to a
temporary file and renamed into place, so concurrent processes never see a partial file.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = [
    "DEFAULT_CFLAGS",
    "CompileError",
    "Kernel",
    "KernelLibrary",
    "backend",
    "cache_dir",
    "cache_key",
    "cflags",
    "compile_functions",
    "compile_stats",
    "dense_function",
    "prune_cache",
]

#: Default optimisation flags (see :func:`cflags`).
DEFAULT_CFLAGS: tuple[str, ...] = ("-O2", "-fno-semantic-interposition", "-fno-tree-vectorize")
#: Default bounds of the kernel cache (see :func:`prune_cache`).
DEFAULT_CACHE_MAX_MB = 512.0
DEFAULT_CACHE_MAX_AGE_DAYS = 30.0

_D = ctypes.POINTER(ctypes.c_double)
_lock = threading.Lock()
_loaded: dict[str, ctypes.CDLL] = {}
# what compile_functions did in this process (compile_stats)
_STATS = {"requests": 0, "compiled": 0}
_RECENT: list[tuple[str, tuple[str, ...], bool]] = []
_RECENT_SIZE = 256


class CompileError(RuntimeError):
    """Raised when generated C code fails to compile."""


def cache_dir() -> Path:
    """Return the directory where generated kernels are cached."""
    d = Path(os.environ.get("SERVOFUNNEL_CACHE", Path.home() / ".cache" / "servofunnel"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _compiler() -> str | None:
    return _find_compiler(os.environ.get("CC") or "", os.environ.get("PATH", ""))


@functools.lru_cache(maxsize=16)
def _find_compiler(cc: str, path: str) -> str | None:
    """The compiler for ``CC`` on ``PATH`` (looked up once per pair: every run asks)."""
    if cc:
        return shutil.which(cc, path=path or None)
    return shutil.which("cc", path=path or None) or shutil.which("gcc", path=path or None)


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
        self._lib = lib
        # the four work pointers, as one ``void*[4]`` for hand-written C (see bind)
        self._ctx = (ctypes.c_void_p * 4)(
            *[ctypes.addressof(b) for b in (self._arg, self._res, self._iw, self._w)]
        )
        self._args = (
            ctypes.addressof(self._arg),
            ctypes.addressof(self._res),
            ctypes.addressof(self._iw),
            ctypes.addressof(self._w),
            0,
        )
        self._run = self._run_c

    def bind(self, symbol: str, *argtypes, restype=ctypes.c_int):
        """Return a C function of the library, called with this kernel's work context.

        The C function must take ``void** ctx`` first: ``ctx[0..3]`` are the kernel's
        ``arg``, ``res``, ``iw`` and ``w`` arrays (the buffers :attr:`inputs` and
        :attr:`outputs` point into), so that hand-written C compiled into the same library
        (``extra_c`` of :func:`compile_functions`) can set inputs and call the generated
        function in one ctypes call. This is the one place where C symbols are bound to
        kernel buffers.

        Parameters
        ----------
        symbol : str
            Name of the C function.
        *argtypes
            ctypes types of the arguments after ``ctx``.
        restype
            ctypes return type (default ``c_int``).

        Returns
        -------
        callable
            ``f(*args)`` calling ``symbol(ctx, *args)``.

        Raises
        ------
        RuntimeError
            On the CasADi VM backend (no compiled library).
        """
        if not self.compiled:
            raise RuntimeError(f"kernel {self.name}: no compiled library (CasADi VM backend)")
        fn = getattr(self._lib, symbol)
        fn.restype = restype
        fn.argtypes = [ctypes.c_void_p, *argtypes]
        return functools.partial(fn, ctypes.addressof(self._ctx))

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
    """Generated C of ``functions`` plus ``extra_c`` (no change of working directory).

    CasADi writes into ``prefix + "kernel.c"``; an absolute prefix in a private
    temporary directory keeps this safe while other threads run (``os.chdir`` would
    change the directory of every thread of the process).
    """
    with tempfile.TemporaryDirectory(prefix="sf_gen_") as tmp:
        cg = ca.CodeGenerator(
            "kernel.c",
            {"with_header": False, "casadi_real": "double", "casadi_int": "long long int"},
        )
        for f in functions:
            cg.add(f)
        cg.generate(str(Path(tmp).resolve()) + os.sep)
        src = Path(tmp, "kernel.c").read_text()
    return src + "\n" + extra_c


@functools.lru_cache(maxsize=8)
def _compiler_version(cc: str) -> str:
    """First line of ``cc --version`` (part of the cache key); ``""`` if it cannot run."""
    try:
        proc = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return ""
    return (proc.stdout or proc.stderr).strip().splitlines()[0] if proc.returncode == 0 else ""


def compile_stats() -> dict:
    """What :func:`compile_functions` did in this process (tests and benchmarks).

    Returns
    -------
    dict
        ``"requests"``: calls that generated C; ``"compiled"``: of those, the ones that ran
        the C compiler (a library neither loaded in this process nor in the disk cache);
        ``"recent"``: the last 256 requests as ``(cache key, function names, compiled)``.
        Code that does not depend on a number (e.g. the sampling period passed in ``p``)
        gives one key for every value of it.
    """
    return {**_STATS, "recent": list(_RECENT)}


def _record(key: str, functions: Sequence[ca.Function], fresh: bool) -> None:
    _STATS["requests"] += 1
    _STATS["compiled"] += int(fresh)
    _RECENT.append((key, tuple(f.name() for f in functions), fresh))
    if len(_RECENT) > _RECENT_SIZE:
        del _RECENT[0]


def cflags() -> list[str]:
    """Return the optimisation flags used for kernels (``SERVOFUNNEL_CFLAGS`` or the default).

    The default, ``-O2 -fno-semantic-interposition -fno-tree-vectorize``:

    * ``-fno-semantic-interposition`` lets gcc inline CasADi's helper functions inside the
      ``-fPIC`` library (they are non-static, so without the flag every call goes through
      the PLT): a warm 15 s run of the torsional bench at 2 kHz took 1.15x less CPU time
      than with plain ``-O2`` (21.4 ms against 24.7 ms, median of 15 runs, on the 2-core
      development VM);
    * ``-fno-tree-vectorize``: generated code moves its work vectors in short copies; gcc's
      vectorizer turns them into 16-byte loads of data just written by 8-byte stores, which
      the CPU cannot forward (a stall of the order of ten cycles each). Without it the same
      run's compiled loop took 8.3 ms against 9.9 ms (median of 40 runs, interleaved
      processes, load 2-3). Hand-written C of the same loop is 7 % *slower* with the flag
      (``benchmarks/bench_sim.py`` times it at both and compares with the faster).

    Neither flag changes results: no floating-point operation is reordered or contracted,
    so they are bit-identical to plain ``-O2`` (tested). ``-O3 -march=native`` is faster
    still but changes results in the last bits and ties a cache entry to one CPU: set it
    explicitly if speed matters more than bit-reproducibility.

    Returns
    -------
    list of str
        The flags, without ``-shared -fPIC`` (always added).
    """
    env = os.environ.get("SERVOFUNNEL_CFLAGS")
    return env.split() if env is not None else list(DEFAULT_CFLAGS)


def cache_key(src: str, compiler: str, flags: Sequence[str]) -> str:
    """Return the cache key of a generated source for one compiler and set of flags.

    Parameters
    ----------
    src : str
        The complete translation unit.
    compiler : str
        Path of the C compiler; its ``--version`` line enters the key too, so an upgraded
        or different compiler never reuses a library built by another.
    flags : sequence of str
        Compiler flags (optimisation flags; ``-shared -fPIC`` are always added).
    """
    h = hashlib.sha256()
    for part in (src, compiler, _compiler_version(compiler), " ".join(flags)):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:20]


def _atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _entries(d: Path) -> dict[str, list[Path]]:
    groups: dict[str, list[Path]] = {}
    for f in d.iterdir():
        name = f.name
        if name.startswith("k_") and (name.endswith(".so") or name.endswith(".c")):
            groups.setdefault(name.split(".", 1)[0], []).append(f)
    return groups


def prune_cache(
    max_bytes: int | None = None,
    max_age_days: float | None = None,
    *,
    directory: Path | None = None,
) -> list[Path]:
    """Remove old kernel cache entries; return the files removed.

    An entry (``k_<key>.so`` and its ``k_<key>.c``) is removed when it was last used more
    than ``max_age_days`` ago, then the least recently used entries are removed until the
    cache holds at most ``max_bytes``. "Used" is the modification time of the ``.so``,
    which :func:`compile_functions` refreshes on every cache hit. Removing a library that
    another process has loaded is safe on POSIX systems (the mapping stays valid); that
    process recompiles it when it asks for it again. Leftover temporary files of an
    interrupted compilation older than one hour are removed too.

    Parameters
    ----------
    max_bytes : int, optional
        Size bound (>= 0) in bytes; default ``SERVOFUNNEL_CACHE_MAX_MB`` (MiB, default
        512).
    max_age_days : float, optional
        Age bound (> 0) in days; default ``SERVOFUNNEL_CACHE_MAX_AGE_DAYS`` (default 30).
    directory : pathlib.Path, optional
        The cache directory (default :func:`cache_dir`).

    Raises
    ------
    ValueError
        If a bound is negative (or the age not > 0), naming the bound.
    """
    if max_bytes is None:
        max_bytes = int(_env_float("SERVOFUNNEL_CACHE_MAX_MB", DEFAULT_CACHE_MAX_MB) * 2**20)
    if max_age_days is None:
        max_age_days = _env_float("SERVOFUNNEL_CACHE_MAX_AGE_DAYS", DEFAULT_CACHE_MAX_AGE_DAYS)
    if not max_bytes >= 0:
        raise ValueError(f"prune_cache: max_bytes must be >= 0, got {max_bytes!r}")
    if not max_age_days > 0:
        raise ValueError(f"prune_cache: max_age_days must be > 0, got {max_age_days!r}")
    d = directory if directory is not None else cache_dir()
    now = time.time()
    removed: list[Path] = []

    def drop(files: list[Path]) -> None:
        for f in files:
            with contextlib.suppress(FileNotFoundError):
                f.unlink()
                removed.append(f)

    with _lock:
        for f in d.glob(".*.tmp"):
            with contextlib.suppress(OSError):
                if now - f.stat().st_mtime > 3600:
                    drop([f])
        entries = []
        for key, files in _entries(d).items():
            try:
                stats = [f.stat() for f in files]
            except FileNotFoundError:
                continue
            pairs = list(zip(files, stats, strict=True))
            so = [st.st_mtime for f, st in pairs if f.suffix == ".so"]
            used = so[0] if so else max(st.st_mtime for _, st in pairs)
            entries.append((used, sum(st.st_size for st in stats), key, files))
        entries.sort()
        keep = []
        for used, size, key, files in entries:
            if now - used > max_age_days * 86400.0:
                drop(files)
            else:
                keep.append((used, size, key, files))
        total = sum(size for _, size, _, _ in keep)
        for _used, size, _key, files in keep:
            if total <= max_bytes:
                break
            drop(files)
            total -= size
    return removed


def _env_float(name: str, default: float) -> float:
    raw = os.environ.get(name)
    if raw is None or raw.strip() == "":
        return default
    try:
        return float(raw)
    except ValueError:
        raise ValueError(f"{name} must be a number, got {raw!r}") from None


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
    cc = _compiler()
    flags = cflags()
    key = cache_key(src, cc, flags)
    with _lock:
        d = cache_dir()
        so = d / f"k_{key}.so"
        if key in _loaded:
            _record(key, functions, False)
            return KernelLibrary(functions, _loaded[key], so)
        if so.exists():
            with contextlib.suppress(OSError):
                os.utime(so)  # least-recently-used bookkeeping for prune_cache
            fresh = False
        else:
            c_file = d / f"k_{key}.c"
            _atomic_write_text(c_file, src)
            fd, tmp_so = tempfile.mkstemp(prefix=f".k_{key}.", suffix=".so.tmp", dir=d)
            os.close(fd)
            cmd = [cc, *flags, "-shared", "-fPIC", "-o", tmp_so, str(c_file), "-lm"]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                os.unlink(tmp_so)
                raise CompileError(
                    f"C compilation failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}"
                )
            os.replace(tmp_so, so)  # atomic: another process sees all or nothing
            fresh = True
        lib = ctypes.CDLL(str(so))
        _loaded[key] = lib
        _record(key, functions, fresh)
    if fresh:
        prune_cache()
    return KernelLibrary(functions, lib, so)
