"""Compile an exported C package and run it from Python (ctypes).

:func:`compile_package` builds the package's shared library with the system compiler
(the same flags as its Makefile); :class:`ExportedController` loads it behind the
controller protocol of :mod:`servofunnel.core.protocols` -- ``reset(t0, dt)``,
``step(t, y) -> u``, ``last``, ``m``, ``log_names`` -- so that the real-time loop can run
the exported C step unchanged in place of the Python one.

The wrapper returns the controller's command (``u_ctrl`` of the C step, before the C
safety policy: the loop applies its own); a Newton failure raises
:class:`~servofunnel.core.feedforward.NewtonFailure` like the Python controller, the
funnel flag is in ``last["outside"]``.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.core.twodof import LOG_FIELDS
from servofunnel.export.buildfiles import STRICT_FLAGS
from servofunnel.export.generate import FAULT_POLICIES
from servofunnel.export.spec import ExportError

__all__ = ["ExportedController", "compile_package", "find_compiler", "load_manifest"]

_D = ctypes.c_double
F_NEWTON = 512


def find_compiler(cxx: bool = False) -> str | None:
    """The C (or C++) compiler to use: ``$CC``/``$CXX``, else ``cc``/``gcc`` (``c++``/``g++``).

    Parameters
    ----------
    cxx : bool, default False
        Look for a C++ compiler (``$CXX``, ``c++``, ``g++``, ``clang++``) instead of a C one
        (``$CC``, ``cc``, ``gcc``, ``clang``).

    Returns
    -------
    str or None
        The compiler command, or ``None`` if none is on the ``PATH``.
    """
    env = os.environ.get("CXX" if cxx else "CC")
    if env and shutil.which(env.split()[0]):
        return env
    for name in ("c++", "g++", "clang++") if cxx else ("cc", "gcc", "clang"):
        if shutil.which(name):
            return name
    return None


def load_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``manifest.json`` of an exported package.

    Parameters
    ----------
    directory : str or os.PathLike
        The package directory written by :func:`~servofunnel.export.export_controller`.

    Returns
    -------
    dict
        The parsed manifest (format ``servofunnel-c-export/1``).

    Raises
    ------
    ExportError
        If it is missing or not a servofunnel C export.
    """
    path = Path(directory) / "manifest.json"
    try:
        man = json.loads(path.read_text())
    except FileNotFoundError:
        raise ExportError(f"{directory}: no manifest.json (not an exported package)") from None
    if man.get("format") != "servofunnel-c-export/1":
        raise ExportError(f"{path}: format {man.get('format')!r} is not servofunnel-c-export/1")
    return man


def compile_package(
    directory: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str] | None = None,
    cxx: bool = False,
    opt: str = "-O2",
) -> Path:
    """Compile the package's sources into a shared library with the strict flags.

    Parameters
    ----------
    directory : path
        The exported package.
    out : path, optional
        Library path (default ``DIR/lib<prefix>.so``, or ``lib<prefix>_cxx.so`` for C++).
    cxx : bool
        Compile the sources as C++11 (``-x c++ -std=c++11``) instead of C99.
    opt : str
        Optimisation flag.

    Returns
    -------
    pathlib.Path
        The library.

    Raises
    ------
    ExportError
        Without a compiler, or when compilation fails (the compiler's first lines).
    """
    d = Path(directory)
    man = load_manifest(d)
    p = man["prefix"]
    cc = find_compiler(cxx)
    if cc is None:
        raise ExportError(
            f"no {'C++' if cxx else 'C'} compiler found (set {'CXX' if cxx else 'CC'})"
        )
    lib = Path(out) if out is not None else d / (f"lib{p}_cxx.so" if cxx else f"lib{p}.so")
    std = ["-x", "c++", "-std=c++11"] if cxx else ["-std=c99"]
    warn = [f for f in STRICT_FLAGS if not f.startswith("-std")]
    cmd = [
        *cc.split(),
        *std,
        *warn,
        opt,
        "-fPIC",
        "-shared",
        "-o",
        str(lib),
        str(d / f"{p}.c"),
        str(d / f"{p}_kernels.c"),
        "-lm",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        head = "\n".join((proc.stderr or proc.stdout).splitlines()[:20])
        raise ExportError(f"compiling {d} failed ({' '.join(cmd)}):\n{head}")
    return lib


class ExportedController:
    """An exported C controller behind the Python controller protocol.

    Parameters
    ----------
    directory : path
        The exported package (``servofunnel export`` or :func:`export_controller`).
    library : path, optional
        A compiled library of it (default: compiled now with :func:`compile_package`).
    params : dict, optional
        Parameter overrides for ``init`` (keys of the C ``params`` struct: ``f_act``,
        ``f_fric``, ``funnel_s``, ``funnel_q``, ``funnel_c``, ``u_max``, ``du_max``,
        ``on_fault`` ("hold", "zero", "stop"), ``max_iter``, ``tol``, ``fb_p`` (list)).

    Attributes
    ----------
    m : int
        Number of inputs.
    log_names : tuple of str
        Names of the logged signals (the Python controller's).
    status : int
        Status bits of the latest C step (safety flags and faults).
    out_u : numpy.ndarray
        The command after the C safety policy of the latest step.

    Raises
    ------
    ExportError
        If the package cannot be compiled or loaded, or a parameter is rejected by
        ``init`` (the C message).
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        library: str | os.PathLike[str] | None = None,
        *,
        params: dict[str, Any] | None = None,
    ):
        d = Path(directory)
        man = load_manifest(d)
        self.manifest = man
        p = man["prefix"]
        lib_path = Path(library) if library is not None else compile_package(d)
        self._lib = ctypes.CDLL(str(lib_path.resolve()))
        m, ny, nlog, npfb = man["m"], man["ny"], man["n_log"], man["n_fb_p"]
        self.m, self.ny, self.dt = m, ny, float(man["dt"])
        self.log_names = tuple(man["log_names"])

        class Params(ctypes.Structure):
            _fields_ = [
                ("f_act", _D),
                ("f_fric", _D),
                ("funnel_s", _D),
                ("funnel_q", _D),
                ("funnel_c", _D),
                ("u_max", _D),
                ("du_max", _D),
                ("on_fault", ctypes.c_int),
                ("max_iter", ctypes.c_int),
                ("tol", _D),
                ("fb_p", _D * npfb),
            ]

        class Out(ctypes.Structure):
            _fields_ = [
                ("u", _D * m),
                ("u_ctrl", _D * m),
                ("u_ffw", _D * m),
                ("u_fb", _D * m),
                ("e", _D * m),
                ("y_ref", _D * m),
                ("psi", _D),
                ("newton_iters", ctypes.c_int),
                ("status", ctypes.c_int),
                ("log", _D * nlog),
            ]

        self._Params, self._Out = Params, Out
        self._par = Params()
        self._out = Out()
        L = self._lib
        sizeof = getattr(L, f"{p}_sizeof")
        sizeof.restype, sizeof.argtypes = ctypes.c_ulong, [ctypes.c_int]
        if sizeof(1) != ctypes.sizeof(Params) or sizeof(2) != ctypes.sizeof(Out):
            raise ExportError(f"{d}: the library's structs do not match manifest.json")
        # the context is opaque here: aligned storage of its size
        self._ctx = (ctypes.c_double * (sizeof(0) // 8 + 1))()
        for fn, args in (
            ("default_params", [ctypes.c_void_p]),
            ("init", [ctypes.c_void_p, ctypes.c_void_p]),
            ("reset", [ctypes.c_void_p, _D]),
            ("step", [ctypes.c_void_p, _D, ctypes.c_void_p, ctypes.c_void_p]),
        ):
            f = getattr(L, f"{p}_{fn}")
            f.argtypes = args
            f.restype = None if fn == "default_params" else ctypes.c_int
            setattr(self, f"_c_{fn}", f)
        strerror = getattr(L, f"{p}_strerror")
        strerror.restype, strerror.argtypes = ctypes.c_char_p, [ctypes.c_int]
        self._strerror = strerror
        self._c_default_params(ctypes.byref(self._par))
        for key, val in (params or {}).items():
            self._set(key, val)
        rc = self._c_init(ctypes.byref(self._ctx), ctypes.byref(self._par))
        if rc < 0:
            raise ExportError(
                f"exported controller {man['name']}: init: {self._strerror(rc).decode()}"
            )
        self._y = np.zeros(ny)
        self._yp = self._y.ctypes.data_as(ctypes.c_void_p)
        self._ctx_p = ctypes.cast(self._ctx, ctypes.c_void_p)
        self._out_p = ctypes.cast(ctypes.byref(self._out), ctypes.c_void_p)
        self._log = np.ctypeslib.as_array(self._out.log)
        self._u_ctrl = np.ctypeslib.as_array(self._out.u_ctrl)
        self.out_u = np.ctypeslib.as_array(self._out.u)
        self._views = self._make_views()
        self.status = 0
        self._t0 = float(man["t0"])

    def _set(self, key: str, val: Any) -> None:
        if key == "on_fault":
            if val not in FAULT_POLICIES:
                raise ExportError(
                    f"on_fault: must be one of {', '.join(FAULT_POLICIES)}, got {val!r}"
                )
            self._par.on_fault = FAULT_POLICIES.index(val)
        elif key == "fb_p":
            vals = list(val)
            if len(vals) != len(self._par.fb_p):
                raise ExportError(f"fb_p: must have {len(self._par.fb_p)} entries, got {len(vals)}")
            for i, v in enumerate(vals):
                self._par.fb_p[i] = float(v)
        elif key == "max_iter":
            self._par.max_iter = int(val)
        elif key in {f for f, _ in self._Params._fields_}:
            setattr(self._par, key, float(val))
        else:
            raise ExportError(f"params: unknown field {key!r}")

    def _make_views(self) -> dict[str, np.ndarray]:
        views: dict[str, np.ndarray] = {}
        i = 0
        for base, vec in LOG_FIELDS:
            k = self.m if vec else 1
            views[base] = self._log[i : i + k]
            i += k
        groups: dict[str, list[int]] = {}
        for j, name in enumerate(self.log_names):
            if name not in views:  # the expanded names too (u[0], ...) and the extras
                views[name] = self._log[j : j + 1]
            if j >= i and "[" in name:
                groups.setdefault(name.split("[")[0], []).append(j)
        for base, idx in groups.items():  # vector extras also under their base name
            if base not in views and idx == list(range(idx[0], idx[0] + len(idx))):
                views[base] = self._log[idx[0] : idx[-1] + 1]
        return views

    def reset(self, t0: float = 0.0, dt: float | None = None) -> None:
        """Start a run at ``t0`` (the C ``reset``).

        Parameters
        ----------
        t0 : float
            Start time in s (with an online feedforward: the exported start time).
        dt : float, optional
            Sampling period in s; must be the exported one.

        Raises
        ------
        ExportError
            If ``dt`` differs from the exported period or the C reset refuses ``t0``.
        """
        if dt is not None and not math.isclose(float(dt), self.dt, rel_tol=1e-12):
            raise ExportError(f"dt: the controller was exported for dt = {self.dt} s, got {dt}")
        rc = self._c_reset(self._ctx_p, float(t0))
        if rc < 0:
            raise ExportError(f"reset(t0={t0}): {self._strerror(rc).decode()}")
        self._log[:] = 0.0

    def step(self, t: float, y: np.ndarray) -> np.ndarray:
        """Return the controller's command for ``[t, t + dt)`` (a view, overwritten next step).

        Parameters
        ----------
        t : float
            Sample instant ``t0 + k dt`` in s (skipped samples are caught up).
        y : array_like, shape (ny,)
            Measurement at ``t``.

        Raises
        ------
        NewtonFailure
            If the feedforward's Newton iteration failed at this step.
        ValueError
            If ``t`` is not on the grid after the previous step (C error -2) or another
            C error occurs.
        """
        self._y[...] = y
        rc = self._c_step(self._ctx_p, t, self._yp, self._out_p)
        self.status = rc
        if rc < 0:
            raise ValueError(f"exported step at t = {t!r}: {self._strerror(rc).decode()}")
        if rc & F_NEWTON:
            from servofunnel.core.feedforward import NewtonFailure

            raise NewtonFailure(
                t + self.dt,
                self.dt,
                int(self._out.newton_iters),
                math.nan,
                float(self._par.tol),
                int(self._par.max_iter),
                "the exported Newton step failed",
            )
        return self._u_ctrl

    @property
    def last(self) -> dict[str, np.ndarray]:
        """Signals of the latest step (views into the C output struct), keyed as the Python's."""
        return self._views

    def sample_block(self, dt: float) -> None:
        """No symbolic form (compiled C): the simulator calls :meth:`step` from Python.

        Parameters
        ----------
        dt : float
            Sampling period in s (unused).

        Returns
        -------
        None
            Always.
        """
        return None
