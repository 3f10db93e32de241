"""FMI 2.0 co-simulation FMUs of an exported controller and of the bench twin.

Both are built from the generated C of :mod:`~servofunnel.export.generate` and
:mod:`~servofunnel.export.twin`, with an FMI wrapper (``template_fmu2*.c``) compiled
against the FMI 2.0 headers of the installed ``fmpy`` package (``fmpy/c-code``; they are
not part of this repository). The FMU holds ``modelDescription.xml``, the binary for this
platform and the C sources it was built from.

* controller FMU: input ``y[i]``; outputs ``u, u_ffw, u_fb, e, y_ref`` (per input),
  ``psi``, ``newton_iters``, ``status``; parameters ``f_act, f_fric, funnel_s, funnel_q,
  funnel_c, u_max, du_max, tol``, the feedback's ``fb_p`` (by name), ``on_fault``,
  ``max_iter``. The communication step is the sample period; at a communication point
  ``t_k`` the outputs are those of the step with the current input ``y_k`` (direct
  feedthrough), ``fmi2DoStep`` moves to ``t_{k+1}``.
* twin FMU: input ``u[i]``; outputs ``y[i]`` (the measurement at ``t_k``) and every
  signal of the simulator's bench log (``y_true``, ``tau``, ``q``, ``v``, ...) of sample
  ``k``; ``fmi2DoStep`` applies ``u_k`` over ``[t_k, t_{k+1})``.

The same two FMUs are also built for FMI 3.0 (``*_fmi3.fmu``): Float64/Int32 scalars, the
same value references plus the independent variable ``time`` (999); every function of the
standard that is not needed is a stub returning ``fmi3Error``, generated from the FMI 3.0
header of fmpy.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import uuid
import zipfile
from pathlib import Path
from typing import Any

from servofunnel.export.buildfiles import STRICT_FLAGS
from servofunnel.export.fmi import (
    fmi_headers,
    fmi_stubs,
    model_description,
    platform_dir,
    variable,
)
from servofunnel.export.native import find_compiler, load_manifest
from servofunnel.export.spec import ExportError

__all__ = ["build_controller_fmu", "build_fmus", "build_twin_fmu"]

_HERE = Path(__file__).parent


def _wrapper(version: str, guid: str, model: str) -> tuple[str, str]:
    """(file name stem, C text) of the FMI wrapper around a model part, stubs filled in."""
    stem = "fmu2" if version == "2.0" else "fmu3"
    stubs, count = fmi_stubs(version)
    text = (_HERE / f"template_{stem}.c").read_text()
    text = text.replace("@STUBS@", stubs).replace("@STUB_COUNT@", str(count))
    return stem, f'#define FMU_GUID "{guid}"\n' + text + model


def _guid(*texts: str) -> str:
    h = hashlib.sha256("\0".join(texts).encode()).hexdigest()
    return "{" + str(uuid.UUID(h[:32])) + "}"


def _finite(x: float | None) -> float:
    """A limit for the FMU's start value: none (``None``/``inf`` in the manifest) -> 1e300."""
    return float(x) if x is not None and math.isfinite(x) else 1e300


def _build(
    ident: str,
    sources: dict[str, str],
    compile_files: list[str],
    md: str,
    out: Path,
    version: str = "2.0",
) -> Path:
    """Compile the FMU binary from ``sources`` (name -> text) and zip the FMU."""
    cc = find_compiler()
    if cc is None:
        raise ExportError("--fmu: no C compiler found (set CC)")
    inc = fmi_headers()
    with tempfile.TemporaryDirectory(prefix="sf_fmu_") as tmp:
        root = Path(tmp)
        src = root / "sources"
        src.mkdir()
        for fname, text in sources.items():
            (src / fname).write_text(text)
        bindir = root / "binaries" / platform_dir(version)
        bindir.mkdir(parents=True)
        so = bindir / f"{ident}.so"
        cmd = [
            *cc.split(),
            *STRICT_FLAGS,
            "-O2",
            "-fPIC",
            "-shared",
            "-fvisibility=hidden",  # only the FMI functions (declared exported) are visible
            f"-I{inc}",
            f"-I{src}",
            "-o",
            str(so),
            *[str(src / f) for f in compile_files],
            "-lm",
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            head = "\n".join((proc.stderr or proc.stdout).splitlines()[:20])
            raise ExportError(f"building FMU {ident} failed:\n{head}")
        (root / "modelDescription.xml").write_text(md)
        out.parent.mkdir(parents=True, exist_ok=True)
        part = out.with_name(out.name + f".part{os.getpid()}")
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
            z.write(root / "modelDescription.xml", "modelDescription.xml")
            z.write(so, f"binaries/{platform_dir(version)}/{ident}.so")
            for f in sorted(sources):
                z.write(src / f, f"sources/{f}")
        os.replace(part, out)
    return out


def build_controller_fmu(
    package: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    stop: float = 15.0,
    version: str = "2.0",
) -> Path:
    """Build the controller FMU from an exported package.

    Parameters
    ----------
    package : path
        The exported C package (``export_controller``).
    out : path
        The ``.fmu`` file to write (its stem is the model identifier).
    stop : float
        Default stop time in s recorded in the FMU.
    version : {"2.0", "3.0"}
        FMI version.

    Returns
    -------
    pathlib.Path
    """
    d = Path(package)
    man = load_manifest(d)
    p, m, ny = man["prefix"], man["m"], man["ny"]
    out = Path(out)
    ident = out.stem
    if not ident.isidentifier():
        raise ExportError(f"FMU name {ident!r}: must be a C identifier (it names the binary)")
    files = {
        f: (d / f).read_text() for f in (f"{p}.h", f"{p}.c", f"{p}_kernels.c", f"{p}_kernels.h")
    }
    guid = _guid(*files.values())
    model = (
        (_HERE / "template_fmu2_controller.c")
        .read_text()
        .replace("@PU@", p.upper())
        .replace("@P@", p)
    )
    stem, wrapper = _wrapper(version, guid, model)
    files[f"{stem}_{ident}.c"] = wrapper
    dflt = man["defaults"]
    v = []
    ix = lambda k: "" if m == 1 else f"[{k}]"  # noqa: E731
    for i in range(ny):
        v.append(
            variable(
                f"y{'' if ny == 1 else f'[{i}]'}",
                i,
                "Real",
                "input",
                "discrete",
                start=0.0,
                desc="measurement at t_k",
            )
        )
    for base, code, desc in (
        ("u", 100, "command held over [t_k, t_k+1) (after the safety policy)"),
        ("u_ffw", 200, "feedforward"),
        ("u_fb", 300, "feedback"),
        ("e", 400, "tracking error"),
        ("y_ref", 500, "reference"),
    ):
        for k in range(m):
            v.append(
                variable(
                    base + ix(k),
                    code + k,
                    "Real",
                    "output",
                    "discrete",
                    initial="calculated",
                    desc=desc,
                )
            )
    v.append(
        variable(
            "psi", 600, "Real", "output", "discrete", initial="calculated", desc="funnel radius"
        )
    )
    v.append(variable("newton_iters", 700, "Integer", "output", "discrete", initial="calculated"))
    v.append(
        variable(
            "status",
            701,
            "Integer",
            "output",
            "discrete",
            initial="calculated",
            desc="status bits of the step",
        )
    )
    s, q, c = dflt["funnel"]
    for name, vr, val in (
        ("f_act", 1000, dflt["f_act"]),
        ("f_fric", 1001, dflt["f_fric"]),
        ("funnel_s", 1002, s),
        ("funnel_q", 1003, q),
        ("funnel_c", 1004, c),
        ("u_max", 1005, _finite(dflt["u_max"])),
        ("du_max", 1006, _finite(dflt["du_max"])),
        ("tol", 1007, dflt["tol"]),
    ):
        v.append(
            variable(
                name, vr, "Real", "parameter", "fixed", initial="exact", start=repr(float(val))
            )
        )
    for i, (nm, val) in enumerate(zip(man["fb_param_names"], dflt["fb_p"], strict=True)):
        v.append(
            variable(
                f"fb.{nm}",
                1100 + i,
                "Real",
                "parameter",
                "fixed",
                initial="exact",
                start=repr(float(val)),
            )
        )
    from servofunnel.export.generate import FAULT_POLICIES

    v.append(
        variable(
            "on_fault",
            1200,
            "Integer",
            "parameter",
            "fixed",
            initial="exact",
            start=FAULT_POLICIES.index(dflt["on_fault"]),
            desc="0 hold, 1 zero, 2 stop",
        )
    )
    v.append(
        variable(
            "max_iter",
            1201,
            "Integer",
            "parameter",
            "fixed",
            initial="exact",
            start=dflt["max_iter"],
        )
    )
    md = model_description(
        version,
        man["name"],
        ident,
        guid,
        v,
        man["dt"],
        stop,
        f"servofunnel controller {man['name']} (feedforward {man['feedforward']}, "
        f"feedback {man['feedback']})",
    )
    return _build(ident, files, [f"{stem}_{ident}.c", f"{p}.c", f"{p}_kernels.c"], md, out, version)


def build_twin_fmu(
    twin_dir: str | os.PathLike[str],
    info: dict[str, Any],
    out: str | os.PathLike[str],
    *,
    prefix: str = "sfc",
    name: str = "bench",
    stop: float = 15.0,
    version: str = "2.0",
) -> Path:
    """Build the bench-twin FMU from the files of :func:`~servofunnel.export.twin.write_twin`.

    Parameters
    ----------
    twin_dir : path
        Where ``write_twin`` wrote ``<prefix>_twin*.c/.h``.
    info : dict
        ``write_twin``'s return value.
    out : path
        The ``.fmu`` to write.
    prefix, name : str
        Symbol prefix and the name recorded.
    stop : float
        Default stop time in s.
    version : {"2.0", "3.0"}
        FMI version.
    """
    d = Path(twin_dir)
    out = Path(out)
    ident = out.stem
    p = prefix
    files = {f: (d / f).read_text() for f in (f"{p}_twin.h", f"{p}_twin.c", f"{p}_twin_kernels.c")}
    guid = _guid(*files.values())
    model = (
        (_HERE / "template_fmu2_twin.c").read_text().replace("@PU@", p.upper()).replace("@P@", p)
    )
    stem, wrapper = _wrapper(version, guid, model)
    files[f"{stem}_{ident}.c"] = wrapper
    m, ny = info["m"], info["ny"]
    v = [
        variable(
            f"u{'' if m == 1 else f'[{i}]'}",
            i,
            "Real",
            "input",
            "discrete",
            start=0.0,
            desc="command held over [t_k, t_k+1)",
        )
        for i in range(m)
    ]
    v += [
        variable(
            f"y{'' if ny == 1 else f'[{i}]'}",
            100 + i,
            "Real",
            "output",
            "discrete",
            initial="calculated",
            desc="measurement at t_k",
        )
        for i in range(ny)
    ]
    for j, nm in enumerate(info["names"]):
        if nm.split("[")[0] != "y":
            v.append(variable(nm, 1000 + j, "Real", "output", "discrete", initial="calculated"))
    md = model_description(
        version, name, ident, guid, v, info["dt"], stop, f"servofunnel bench twin of {name}"
    )
    return _build(
        ident, files, [f"{stem}_{ident}.c", f"{p}_twin.c", f"{p}_twin_kernels.c"], md, out, version
    )


def build_fmus(
    exp: Any,
    package: str | os.PathLike[str],
    *,
    prefix: str = "sfc",
    versions: tuple[str, ...] = ("2.0", "3.0"),
) -> list[Path]:
    """The controller and twin FMUs of an experiment next to its exported package.

    Parameters
    ----------
    exp : Experiment
        The experiment (its bench, rate, duration and seed make the twin).
    package : path
        The exported controller package; the FMUs go to ``package/fmu/``.
    prefix : str
        The package's symbol prefix.
    versions : tuple of {"2.0", "3.0"}
        FMI versions to build (FMI 3.0 files are named ``*_fmi3.fmu``).

    Returns
    -------
    list of pathlib.Path
        ``[controller.fmu, twin.fmu]`` per version.
    """
    import numpy as np

    from servofunnel.experiments.build import build_bench, build_reference
    from servofunnel.export.twin import write_twin

    cfg = exp.config
    d = Path(package)
    fdir = d / "fmu"
    fdir.mkdir(parents=True, exist_ok=True)
    rate, duration, seed = exp.rate, exp.duration, int(cfg["seed"])
    ref = build_reference(cfg)
    dt = 1.0 / rate
    y_ref_max = float(np.max(np.abs(ref(np.arange(round(duration / dt) + 1) * dt))))
    twin_src = d / "twin"
    info = write_twin(
        build_bench(cfg),
        rate,
        duration,
        seed,
        twin_src,
        prefix=prefix,
        name=exp.name,
        y_ref_max=y_ref_max,
    )
    paths = []
    for version in versions:
        if version not in ("2.0", "3.0"):
            raise ExportError(f"FMI version: must be 2.0 or 3.0, got {version!r}")
        tail = "" if version == "2.0" else "_fmi3"
        paths.append(
            build_controller_fmu(
                d, fdir / f"{prefix}_controller{tail}.fmu", stop=duration, version=version
            )
        )
        paths.append(
            build_twin_fmu(
                twin_src,
                info,
                fdir / f"{prefix}_twin{tail}.fmu",
                prefix=prefix,
                name=exp.name,
                stop=duration,
                version=version,
            )
        )
    shutil.rmtree(twin_src / "__pycache__", ignore_errors=True)
    return paths
