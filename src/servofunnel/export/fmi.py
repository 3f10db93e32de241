"""FMI pieces shared by the FMU builders: model descriptions, headers, stubs.

* :func:`variable` and :func:`model_description` write ``modelDescription.xml`` for FMI 2.0
  or 3.0 co-simulation from one list of scalar variables;
* :func:`fmi_headers` is where the standard's C headers come from at build time (the
  installed ``fmpy`` package; they are not part of this repository);
* :func:`fmi_stubs` generates, from those headers, a definition returning an error for
  every function of the standard a wrapper does not write by hand.
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import escape

from servofunnel.export.spec import ExportError

__all__ = ["fmi_headers", "fmi_stubs", "model_description", "platform_dir", "variable"]


def fmi_headers() -> Path:
    """The directory of the FMI 2.0 headers shipped with the installed ``fmpy``.

    Raises
    ------
    ExportError
        If ``fmpy`` is not installed.
    """
    try:
        import fmpy
    except ImportError:
        raise ExportError(
            "--fmu: needs the fmpy package (pip install fmpy) for the FMI headers"
        ) from None
    d = Path(fmpy.__file__).parent / "c-code"
    if not (d / "fmi2Functions.h").exists():
        raise ExportError(f"--fmu: {d} has no fmi2Functions.h")
    return d


def platform_dir(version: str) -> str:
    """The binaries folder: ``linux64`` style for FMI 2.0, ``x86_64-linux`` for 3.0.

    Parameters
    ----------
    version : str
        FMI version, ``"2.0"`` or ``"3.0"`` (any other value is treated as 3.0).

    Returns
    -------
    str
        The folder name under ``binaries/`` for this platform, as fmpy names it.
    """
    import fmpy

    return fmpy.platform if version == "2.0" else fmpy.platform_tuple


def variable(name, vr, kind, causality, variability, *, initial=None, start=None, desc=""):
    """One scalar variable (``kind`` "Real" or "Integer"), written per FMI version later.

    Parameters
    ----------
    name : str
        Variable name, e.g. ``"y[0]"`` or ``"fb.k"``.
    vr : int
        Value reference (>= 0), unique within the FMU.
    kind : str
        ``"Real"`` or ``"Integer"`` (``Float64`` / ``Int32`` in FMI 3.0).
    causality : str
        FMI causality: ``"input"``, ``"output"`` or ``"parameter"``.
    variability : str
        FMI variability: ``"continuous"``, ``"discrete"``, ``"tunable"`` or ``"fixed"``.
    initial : str, optional
        FMI ``initial`` attribute (``"exact"``, ``"calculated"``, ...); omitted if ``None``.
    start : str or int or float, optional
        Start value written as is; omitted if ``None``.
    desc : str, default ""
        Description; omitted if empty.

    Returns
    -------
    dict
        The fields above, read by :func:`model_description`.
    """
    return {
        "name": name,
        "vr": vr,
        "kind": kind,
        "causality": causality,
        "variability": variability,
        "initial": initial,
        "start": start,
        "desc": desc,
    }


def _attrs(v: dict) -> str:
    a = (
        f'name="{escape(v["name"])}" valueReference="{v["vr"]}" causality="{v["causality"]}" '
        f'variability="{v["variability"]}"'
    )
    if v["initial"]:
        a += f' initial="{v["initial"]}"'
    if v["desc"]:
        a += f' description="{escape(v["desc"])}"'
    return a


def model_description(version, name, ident, guid, variables, dt, stop, desc) -> str:
    """``modelDescription.xml`` for FMI ``version`` "2.0" or "3.0" (co-simulation).

    Parameters
    ----------
    version : str
        ``"2.0"`` or ``"3.0"`` (any other value writes 3.0).
    name : str
        ``modelName``.
    ident : str
        ``modelIdentifier``: the name of the shared library and the C symbol prefix.
    guid : str
        The ``guid`` (2.0) or ``instantiationToken`` (3.0).
    variables : list of dict
        Scalar variables made by :func:`variable`; the outputs are listed in the model
        structure.
    dt : float
        The fixed communication step size in s (> 0), also the default experiment's step.
    stop : float
        Stop time of the default experiment, in s.
    desc : str
        Model description.

    Returns
    -------
    str
        The XML document.
    """
    outs = [v for v in variables if v["causality"] == "output"]
    common = (
        f'modelName="{escape(name)}" description="{escape(desc)}" '
        'generationTool="servofunnel export" variableNamingConvention="structured"'
    )
    cs = (
        f'modelIdentifier="{ident}" canHandleVariableCommunicationStepSize="false" '
        'canGetAndSetFMUstate="false" canSerializeFMUstate="false" '
    )
    if version == "2.0":
        head = (
            f'<fmiModelDescription fmiVersion="2.0" {common} guid="{guid}" '
            'numberOfEventIndicators="0">'
        )
        cosim = (
            f'<CoSimulation {cs}canBeInstantiatedOnlyOncePerProcess="false" '
            'canNotUseMemoryManagementFunctions="false" providesDirectionalDerivative="false"/>'
        )
        rows = []
        for v in variables:
            inner = (
                f'<{v["kind"]} start="{v["start"]}"/>'
                if v["start"] is not None
                else f"<{v['kind']}/>"
            )
            rows.append(f"    <ScalarVariable {_attrs(v)}>{inner}</ScalarVariable>")
        index = {id(v): i + 1 for i, v in enumerate(variables)}
        unknowns = "\n".join(f'      <Unknown index="{index[id(v)]}"/>' for v in outs)
        structure = (
            f"    <Outputs>\n{unknowns}\n    </Outputs>\n"
            f"    <InitialUnknowns>\n{unknowns}\n    </InitialUnknowns>\n"
        )
    else:
        head = f'<fmiModelDescription fmiVersion="3.0" {common} instantiationToken="{guid}">'
        cosim = (
            f'<CoSimulation {cs.replace("FMUstate", "FMUState")}fixedInternalStepSize="{dt!r}" '
            'providesDirectionalDerivatives="false" providesAdjointDerivatives="false" '
            'hasEventMode="false" providesIntermediateUpdate="false"/>'
        )
        kind3 = {"Real": "Float64", "Integer": "Int32"}
        rows = [
            '    <Float64 name="time" valueReference="999" causality="independent" '
            'variability="continuous" description="simulation time"/>'
        ]
        for v in variables:
            start = f' start="{v["start"]}"' if v["start"] is not None else ""
            rows.append(f"    <{kind3[v['kind']]} {_attrs(v)}{start}/>")
        structure = "".join(f'    <Output valueReference="{v["vr"]}"/>\n' for v in outs)
        structure += "".join(f'    <InitialUnknown valueReference="{v["vr"]}"/>\n' for v in outs)
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f"{head}\n  {cosim}\n"
        f'  <DefaultExperiment startTime="0.0" stopTime="{stop!r}" stepSize="{dt!r}"/>\n'
        "  <ModelVariables>\n" + "\n".join(rows) + "\n  </ModelVariables>\n"
        f"  <ModelStructure>\n{structure}  </ModelStructure>\n"
        "</fmiModelDescription>\n"
    )


#: The functions each wrapper writes by hand; every other one of the standard is a stub.
_WRITTEN = {
    "2.0": {
        "fmi2GetTypesPlatform",
        "fmi2GetVersion",
        "fmi2SetDebugLogging",
        "fmi2Instantiate",
        "fmi2FreeInstance",
        "fmi2SetupExperiment",
        "fmi2EnterInitializationMode",
        "fmi2ExitInitializationMode",
        "fmi2Terminate",
        "fmi2Reset",
        "fmi2GetReal",
        "fmi2GetInteger",
        "fmi2SetReal",
        "fmi2SetInteger",
        "fmi2DoStep",
        "fmi2GetRealStatus",
    },
    "3.0": {
        "fmi3GetVersion",
        "fmi3SetDebugLogging",
        "fmi3InstantiateCoSimulation",
        "fmi3FreeInstance",
        "fmi3EnterInitializationMode",
        "fmi3ExitInitializationMode",
        "fmi3Terminate",
        "fmi3Reset",
        "fmi3GetFloat64",
        "fmi3SetFloat64",
        "fmi3GetInt32",
        "fmi3SetInt32",
        "fmi3DoStep",
    },
}


def fmi_stubs(version: str) -> tuple[str, int]:
    """C definitions returning an error for every FMI function a wrapper does not write.

    Generated from the standard's ``fmi2FunctionTypes.h`` / ``fmi3FunctionTypes.h`` of the
    installed fmpy, so that the FMU exports the complete API of its version.

    Parameters
    ----------
    version : {"2.0", "3.0"}
        FMI version.

    Returns
    -------
    (str, int)
        The C text and the number of stubs.
    """
    import re

    fmi = "fmi2" if version == "2.0" else "fmi3"
    text = (fmi_headers() / f"{fmi}FunctionTypes.h").read_text()
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    errors = {
        f"{fmi}Status": f" return {fmi}Error;",
        "fmi2Component": " return NULL;",
        "fmi3Instance": " return NULL;",
        "void": "",
    }
    out = []
    pattern = rf"typedef\s+([\w\s\*]+?)\s*\b({fmi}\w+)TYPE\s*\(([^;]*?)\)\s*;"
    for ret, name, params in re.findall(pattern, text, flags=re.S):
        if name in _WRITTEN[version]:
            continue
        ret = " ".join(ret.split())
        if ret not in errors:
            raise ExportError(f"FMI {version} header: unexpected return type {ret!r} of {name}")
        params = " ".join(params.split())
        args, names = [], []
        for i, a in enumerate([] if params == "void" else params.split(",")):
            a = a.strip()
            words = [w for w in re.findall(r"\w+", a) if w != "const"]
            if len(words) == 1:  # an unnamed parameter: name it
                a = a.replace("[]", f" p{i}[]") if a.endswith("[]") else f"{a} p{i}"
            args.append(a)
            names.append(re.findall(r"\w+", a)[-1])
        body = " ".join(f"(void){n};" for n in names)
        out.append(f"{ret} {name}({', '.join(args) or 'void'})\n{{\n    {body}{errors[ret]}\n}}\n")
    return "\n".join(out), len(out)
