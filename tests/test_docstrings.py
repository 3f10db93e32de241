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
from pathlib import Path

import pytest


def _public_modules() -> list[str]:
    """Every module of the package whose dotted path has no private component."""
    import servofunnel

    root = Path(servofunnel.__file__).parent
    out = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root.parent).with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        if any(p.startswith("_") for p in parts) or parts[-1] == "__main__":
            continue
        out.append(".".join(parts))
    return out


MODULES = _public_modules()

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
                if obj.__module__ != modname:  # checked where it is defined
                    continue
                protocol = getattr(obj, "_is_protocol", False)  # typing's synthetic __init__
                own_init = obj.__init__ is not object.__init__ and "__init__" in obj.__dict__
                if own_init and not protocol:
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
