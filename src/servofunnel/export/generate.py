"""Write a self-contained C99 source package of a controller.

:func:`export_controller` is the entry point: controller object in, directory out::

    DIR/
      <prefix>.h            the documented API (init, reset, step, params, signals)
      <prefix>.c            feedforward Newton step or table, combination, safety policy
      <prefix>_kernels.c/.h residual, Jacobian and feedback kernels (CasADi-generated C)
      main.c                example: replay a CSV of measurements, write the commands
      Makefile, CMakeLists.txt   static and shared library, the example
      manifest.json         sizes, names, default parameters (read by the ctypes wrapper)

The generated code needs only a C99 (or C++) compiler and ``libm``: no CasADi, no Python.
Numbers are written with 17 significant digits (they read back bit for bit).
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from servofunnel.export.buildfiles import CMAKELISTS, MAIN_C, MAKEFILE
from servofunnel.export.spec import ControllerSpec, ExportError, controller_spec
from servofunnel.rt.safety import FAULT_POLICIES, check_limits
from servofunnel.sim.files import atomic_write_text, write_json_atomic
from servofunnel.sim.results import collect_versions

__all__ = ["FAULT_POLICIES", "export_controller", "write_package"]

_HERE = Path(__file__).parent


def c_number(x: float) -> str:
    """A C literal that reads back as exactly ``x`` (``HUGE_VAL``/``NAN`` for non-finite)."""
    x = float(x)
    if math.isnan(x):
        return "NAN"
    if math.isinf(x):
        return "HUGE_VAL" if x > 0 else "(-HUGE_VAL)"
    r = repr(x)
    return r if ("." in r or "e" in r or "n" in r) else r + ".0"


def c_array(name: str, values: Any, *, per_line: int = 4) -> str:
    """``static const double name[N] = {...};`` (at least one entry)."""
    v = np.asarray(values, dtype=float).reshape(-1)
    if v.size == 0:
        v = np.zeros(1)
    items = [c_number(x) for x in v]
    lines = [", ".join(items[i : i + per_line]) for i in range(0, len(items), per_line)]
    body = ",\n    ".join(lines)
    return f"static const double {name}[{v.size}] = {{\n    {body}\n}};"


def _check_prefix(prefix: str) -> str:
    if not (prefix and prefix.isidentifier() and prefix.isascii() and prefix == prefix.lower()):
        raise ExportError(
            f"--prefix: must be a lower-case C identifier (letters, digits, _), got {prefix!r}"
        )
    return prefix


def generate_c(functions: list[ca.Function], filename: str) -> str:
    """Standalone C of CasADi ``functions`` (``double``, ``long long``, no export macros).

    Every parameter of every generated function is marked used (:func:`_void_params`),
    so that the text compiles with ``-Wall -Wextra -pedantic -Werror``.
    """
    import tempfile

    with tempfile.TemporaryDirectory(prefix="sf_export_") as tmp:
        cg = ca.CodeGenerator(
            filename,
            {
                "with_header": False,
                "with_export": False,
                "casadi_real": "double",
                "casadi_int": "long long int",
            },
        )
        for f in functions:
            cg.add(f)
        cg.generate(str(Path(tmp).resolve()) + os.sep)
        return _void_params(Path(tmp, filename).read_text())


def work_sizes(functions: list[ca.Function]) -> dict[str, int]:
    """The CasADi work-array sizes ``SZ_ARG, SZ_RES, SZ_IW, SZ_W`` (max over ``functions``)."""
    return {
        "SZ_ARG": max(f.sz_arg() for f in functions),
        "SZ_RES": max(f.sz_res() for f in functions),
        "SZ_IW": max(1, *(f.sz_iw() for f in functions)),
        "SZ_W": max(1, *(f.sz_w() for f in functions)),
    }


def _kernels(spec: ControllerSpec, prefix: str) -> tuple[str, str]:
    """CasADi C of the kernels (functions named ``<prefix>_fb``, ``_ffw_res``, ``_ffw_jac``)."""
    fns = [_renamed(spec.fb_fn, f"{prefix}_fb")]
    if spec.ffw_mode == "online":
        fns += [
            _renamed(spec.ffw_res, f"{prefix}_ffw_res"),
            _renamed(spec.ffw_jac, f"{prefix}_ffw_jac"),
        ]
    src = generate_c(fns, f"{prefix}_kernels.c")
    up = prefix.upper()
    sizes = work_sizes(fns)
    protos = "\n".join(
        f"int {f.name()}(const double** arg, double** res, long long int* iw, double* w, int mem);"
        for f in fns
    )
    head = "\n".join(
        [
            f"/* {prefix}_kernels.h -- generated kernels of {prefix}.c (private header) */",
            f"#ifndef {up}_KERNELS_H",
            f"#define {up}_KERNELS_H",
            "#ifdef __cplusplus",
            'extern "C" {',
            "#endif",
            *(f"#define {up}_K_{k} {v}" for k, v in sizes.items()),
            f"#define {up}_K_NFBLOG {max(1, spec.fb_fn.numel_out(2))}",
            protos,
            "#ifdef __cplusplus",
            "}",
            "#endif",
            "#endif",
            "",
        ]
    )
    src = (
        f"/* {prefix}_kernels.c -- generated by servofunnel export, CasADi {ca.__version__} */\n"
        + src
    )
    return src, head


_DEF = re.compile(r"^(?:static |CASADI_SYMBOL_EXPORT )*[A-Za-z_][\w \*]*?\b\w+\(([^()]*)\) \{$")


def _void_params(src: str) -> str:
    """Mark every parameter of every generated function as used (``(void)name;``).

    CasADi's C has functions with unused parameters (``iw``, ``w``, ``mem``), which
    ``-Wextra -Werror`` rejects; the casts change nothing else.
    """
    out = []
    for line in src.splitlines():
        out.append(line)
        m = _DEF.match(line)
        if m and m.group(1).strip() not in ("", "void"):
            names = [re.findall(r"\w+", a)[-1] for a in m.group(1).split(",")]
            out.append("  " + " ".join(f"(void){n};" for n in names))
    return "\n".join(out) + "\n"


def _renamed(fn: ca.Function, name: str) -> ca.Function:
    """The same expression graph under another function name."""
    args = fn.sx_in()
    return ca.Function(name, args, fn.call(args), fn.name_in(), fn.name_out())


def _substitute(template: str, values: dict[str, str]) -> str:
    for key, val in values.items():
        template = template.replace(f"@{key}@", val)
    left = re.search(r"@[A-Z_]+@", template)
    if left:
        raise RuntimeError(f"unfilled template field {left.group(0)}")
    return template


def _c_strings(names) -> str:
    return ", ".join('"' + n.replace('"', "") + '"' for n in names)


def _data(spec: ControllerSpec) -> str:
    parts = []
    n_x = spec.fb_x0.size
    parts.append(c_array("fb_x0", spec.fb_x0 if n_x else np.zeros(1)))
    if spec.ffw_mode == "online":
        parts += [
            f"#define FFW_BDF2 {1 if spec.ffw_bdf2 else 0}",
            c_array("ffw_st0", spec.ffw_st0),
            c_array("ffw_rs", spec.ffw_rs),
            c_array("ffw_p", spec.ffw_p),
        ]
    if spec.ffw_mode == "table":
        u = spec.table_u
        parts += [
            f"#define TAB_T0 {c_number(spec.table_t0)}",
            f"#define TAB_DT {c_number(spec.table_dt)}",
            f"#define TAB_T_END {c_number(spec.table_t_end)}",
            f"#define TAB_K {u.shape[0]}",
            f"#define TAB_LINEAR {1 if spec.table_linear else 0}",
            c_array("tab_u", u.reshape(-1)),
        ]
    if spec.fb_kind != "none":
        idx = {n: i for i, n in enumerate(spec.fb_log_names)}
        parts += [f"#define FB_OUTSIDE {idx['outside']}", f"#define PSI_EXPR fblog[{idx['psi']}]"]
    else:
        parts += ["#define PSI_EXPR NAN"]
    return "\n".join(parts)


def _defaults(spec: ControllerSpec, u_max: float, du_max: float, on_fault: str) -> str:
    s, q, c = spec.funnel
    lines = [
        f"p->f_act = {c_number(spec.f_act)};",
        f"p->f_fric = {c_number(spec.f_fric)};",
        f"p->funnel_s = {c_number(s)};",
        f"p->funnel_q = {c_number(q)};",
        f"p->funnel_c = {c_number(c)};",
        f"p->u_max = {c_number(u_max)};",
        f"p->du_max = {c_number(du_max)};",
        f"p->on_fault = {FAULT_POLICIES.index(on_fault)};",
        f"p->max_iter = {spec.max_iter};",
        f"p->tol = {c_number(spec.tol)};",
    ]
    lines += [f"p->fb_p[{i}] = {c_number(v)};" for i, v in enumerate(spec.fb_p)]
    return "\n".join("    " + ln for ln in lines)


def _docs(spec: ControllerSpec) -> dict[str, str]:
    if spec.ffw_mode == "online":
        ffw = (
            f"servo-constraint inverse model, one {'BDF2' if spec.ffw_bdf2 else 'implicit-Euler'} "
            f"Newton solve per sample (at most max_iter updates), n = {spec.nq} coordinates"
        )
    elif spec.ffw_mode == "table":
        ffw = (
            f"lookup table of {spec.table_u.shape[0]} samples at dt = {spec.table_dt:g} s "
            f"({'linear' if spec.table_linear else 'hold'} read-out)"
        )
    else:
        ffw = "none"
    s, q, c = spec.funnel
    fb = (
        "none"
        if spec.fb_kind == "none"
        else f"{spec.fb_kind}, funnel psi(t) = "
        + (
            f"s exp(-q t) + c (s = {s:g}, q = {q:g}, c = {c:g})"
            if spec.funnel_kind == "exponential"
            else f"c (c = {c:g})"
        )
    )
    fric = "1" if spec.friction_mode == "constant" else "sign(y_ref_0(t))"
    return {"FFW_DOC": ffw, "FB_DOC": fb, "FRICTION_DOC": fric}


def write_package(
    spec: ControllerSpec,
    out: str | os.PathLike[str],
    *,
    prefix: str = "sfc",
    u_max: float = math.inf,
    du_max: float = math.inf,
    on_fault: str = "stop",
) -> Path:
    """Write the C package of ``spec`` into ``out`` (see :func:`export_controller`).

    Parameters
    ----------
    spec : ControllerSpec
        The controller's CasADi functions and dimensions.
    out : str or os.PathLike
        Output directory, created if missing.
    prefix : str, default "sfc"
        Lower-case C identifier prefixed to every symbol (``<prefix>_step``).
    u_max : float, default inf
        Default command limit of the safety policy, in input units (> 0; ``inf`` for none).
    du_max : float, default inf
        Default rate limit of the safety policy, in input units per s (> 0; ``inf`` for
        none).
    on_fault : {"hold", "zero", "stop"}, default "stop"
        Default fault policy.

    Returns
    -------
    pathlib.Path
        The output directory.

    Raises
    ------
    ExportError
        If ``prefix``, ``u_max``, ``du_max`` or ``on_fault`` is out of range, or ``out``
        cannot be created.
    """
    prefix = _check_prefix(prefix)
    check_limits(u_max, du_max, on_fault, ExportError)
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"--out: cannot create the directory {out}: {exc.strerror}") from None
    up = prefix.upper()
    nq = spec.nq
    m = spec.m
    log_assemble = "\n".join(f"    c->log[{i}] = {src};" for i, src in enumerate(spec.log_sources))
    values = {
        "P": prefix,
        "PU": up,
        "NAME": spec.name,
        "VERSION": collect_versions()["servofunnel"],
        "M": str(m),
        "NY": str(spec.ny),
        "NLOG": str(len(spec.log_names)),
        "NPFB": str(max(1, spec.fb_p.size)),
        "DT": c_number(spec.dt),
        "T0": c_number(spec.t0),
        "NQ": str(nq),
        "NST": str(4 * nq + m),
        "NZ": str(spec.nz if spec.ffw_mode == "online" else m),
        "NYR": str(max(1, spec.n_yr)),
        "NXFB": str(max(1, spec.fb_x0.size)),
        "NPM": str(spec.ffw_p.size if spec.ffw_p is not None else 1),
        "FFW_MODE": {"none": "FFW_NONE", "online": "FFW_ONLINE", "table": "FFW_TABLE"}[
            spec.ffw_mode
        ],
        "FRICTION_SIGN": "1" if spec.friction_mode == "reference" else "0",
        "HAS_FB": "0" if spec.fb_kind == "none" else "1",
        "DATA": _data(spec),
        "LOG_NAMES": _c_strings(spec.log_names),
        "FB_PARAM_NAMES": _c_strings(spec.fb_p_names),
        "DEFAULTS": _defaults(spec, u_max, du_max, on_fault),
        "LOG_ASSEMBLE": log_assemble,
        "LOG_ITERS": str(spec.iters_index),
        **_docs(spec),
    }
    header = _substitute((_HERE / "template_controller.h").read_text(), values)
    source = _substitute((_HERE / "template_controller.c").read_text(), values)
    ksrc, khead = _kernels(spec, prefix)
    files = {
        f"{prefix}.h": header,
        f"{prefix}.c": source,
        f"{prefix}_kernels.c": ksrc,
        f"{prefix}_kernels.h": khead,
        "main.c": _substitute(MAIN_C, values),
        "Makefile": _substitute(MAKEFILE, values),
        "CMakeLists.txt": _substitute(CMAKELISTS, values),
    }
    for name, text in files.items():
        atomic_write_text(out / name, text)
    manifest = {
        "format": "servofunnel-c-export/1",
        "name": spec.name,
        "prefix": prefix,
        "m": m,
        "ny": spec.ny,
        "dt": spec.dt,
        "t0": spec.t0,
        "feedforward": spec.ffw_mode,
        "feedback": spec.fb_kind,
        "friction_mode": spec.friction_mode,
        "n_log": len(spec.log_names),
        "n_fb_p": max(1, spec.fb_p.size),
        "n_q": nq,
        "n_x_fb": max(1, spec.fb_x0.size),
        "log_names": list(spec.log_names),
        "fb_param_names": list(spec.fb_p_names),
        "defaults": {
            "f_act": spec.f_act,
            "f_fric": spec.f_fric,
            "funnel": list(spec.funnel),
            "u_max": u_max,
            "du_max": du_max,
            "on_fault": on_fault,
            "max_iter": spec.max_iter,
            "tol": spec.tol,
            "fb_p": [float(v) for v in spec.fb_p],
        },
        "files": sorted(files),
    }
    write_json_atomic(manifest, out / "manifest.json")
    return out


def export_controller(
    ctrl: Any,
    out: str | os.PathLike[str],
    *,
    name: str = "controller",
    prefix: str = "sfc",
    dt: float | None = None,
    u_max: float = math.inf,
    du_max: float = math.inf,
    on_fault: str = "stop",
) -> Path:
    """Export ``ctrl`` as a self-contained C99 source package into ``out``.

    Parameters
    ----------
    ctrl : TwoDOFController or a funnel feedback controller
        The controller (online or table feedforward, first-order, sampled-data or
        relative-degree-r funnel feedback, either part optional).
    out : path
        Directory to write (created; files are replaced atomically).
    name : str
        Name recorded in the files.
    prefix : str
        Lower-case C identifier prefixed to every symbol (``<prefix>_step``), so that
        several exported controllers link into one program.
    dt : float, optional
        Sampling period in s (default: the online feedforward's; needed otherwise).
    u_max, du_max : float
        Default command limit and rate limit (per s) of the safety policy (> 0; ``inf``
        for none); settable at ``init``.
    on_fault : {"hold", "zero", "stop"}
        Default fault policy.

    Returns
    -------
    pathlib.Path
        ``out``.

    Raises
    ------
    ExportError
        For a controller part that cannot be exported or a bad option (one line naming it).
    """
    spec = controller_spec(ctrl, name=name, dt=dt)
    return write_package(spec, out, prefix=prefix, u_max=u_max, du_max=du_max, on_fault=on_fault)
