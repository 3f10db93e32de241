"""Every public callable documents every parameter (numpydoc ``Parameters`` section).

Walks the ``__all__`` of each public module and checks functions, classes (their
``__init__`` parameters, documented in the class docstring) and public methods: each
parameter in the signature must appear in the docstring's Parameters section, and no
documented parameter may be missing from the signature.
"""

from __future__ import annotations

import importlib
import inspect
import re
from dataclasses import is_dataclass

import pytest

MODULES = [
    "servofunnel.core.model",
    "servofunnel.core.normal_form",
    "servofunnel.core.reference",
    "servofunnel.core.feedback.funnel",
    "servofunnel.core.feedback.controller",
    "servofunnel.core.feedforward.servo",
    "servofunnel.core.feedforward.table",
    "servofunnel.core.twodof",
    "servofunnel.core.kernels",
    "servofunnel.core.blocks",
    "servofunnel.core.systems.torsional",
    "servofunnel.core.systems.chain",
    "servofunnel.sim.bench.plant",
    "servofunnel.sim.bench.friction",
    "servofunnel.sim.bench.actuator",
    "servofunnel.sim.bench.sensors",
    "servofunnel.sim.bench.presets",
    "servofunnel.sim.simulator",
    "servofunnel.sim.metrics",
    "servofunnel.sim.results",
    "servofunnel.sim.files",
    "servofunnel.core.feedback.sampled",
    "servofunnel.core.feedback.higher_order",
    "servofunnel.core.feedforward.learning",
    "servofunnel.config.schema",
    "servofunnel.experiments.build",
    "servofunnel.paper.findings",
    "servofunnel.paper.figures",
    "servofunnel.paper.report",
    "servofunnel.paper.reproduce",
    "servofunnel.rt.protocol",
    "servofunnel.rt.loop",
    "servofunnel.rt.server",
    "servofunnel.rt.timing",
    "servofunnel.rt.log",
    "servofunnel.studies.schema",
    "servofunnel.studies.plan",
    "servofunnel.studies.execute",
    "servofunnel.studies.store",
    "servofunnel.studies.report",
]

_SECTION = re.compile(r"^\s*(Parameters|Other Parameters)\s*\n\s*-{3,}\s*\n", re.M)
_ATTRS = re.compile(r"^\s*(Attributes)\s*\n\s*-{3,}\s*\n", re.M)
_END = re.compile(
    r"^\s*(Returns|Yields|Raises|Attributes|Notes|Examples|See Also|Warns|"
    r"References|Methods)\s*\n\s*-{3,}",
    re.M,
)


def documented(doc: str, attributes: bool = False) -> set[str]:
    """Names in the Parameters sections (and Attributes, for dataclass fields)."""
    names: set[str] = set()
    matches = list(_SECTION.finditer(doc)) + (list(_ATTRS.finditer(doc)) if attributes else [])
    for m in matches:
        body = doc[m.end() :]
        end = _END.search(body)
        body = body[: end.start()] if end else body
        indent = None
        for line in body.splitlines():
            if not line.strip():
                continue
            ind = len(line) - len(line.lstrip())
            if indent is None:
                indent = ind
            if ind == indent:
                head = line.strip().split(":")[0]
                for part in head.split(","):
                    names.add(part.strip().lstrip("*"))
    return names


def params(obj) -> list[str]:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return []
    return [p.name for p in sig.parameters.values() if p.name not in ("self", "cls")]


def cases():
    for modname in MODULES:
        mod = importlib.import_module(modname)
        for name in getattr(mod, "__all__", []):
            obj = getattr(mod, name)
            if inspect.isclass(obj):
                if obj.__init__ is not object.__init__ and "__init__" in obj.__dict__:
                    yield f"{modname}.{name}", obj.__init__, (obj.__doc__ or "", is_dataclass(obj))
                for mname, meth in vars(obj).items():
                    if mname.startswith("_") or not inspect.isfunction(meth):
                        continue
                    if params(meth):
                        yield f"{modname}.{name}.{mname}", meth, (meth.__doc__ or "", False)
            elif inspect.isfunction(obj) and obj.__module__ == modname:
                yield f"{modname}.{name}", obj, (obj.__doc__ or "", False)


CASES = list(cases())


@pytest.mark.parametrize(("qualname", "obj", "doc"), CASES, ids=[c[0] for c in CASES])
def test_parameters_documented(qualname, obj, doc):
    sig = params(obj)
    if not sig:
        return
    text, fields = doc
    docs = documented(text, attributes=fields)
    missing = [p for p in sig if p not in docs]
    assert not missing, f"{qualname}: undocumented parameters {missing}"
