"""Import paths of the flat 0.1 layout, kept working with a ``DeprecationWarning``.

Release 0.1 kept every module at the package root (``servofunnel.bench``,
``servofunnel.feedback``, ``servofunnel.combined``, ...). The tree is now arranged by layer
(``servofunnel.core``, ``servofunnel.sim``, ...). A finder on ``sys.meta_path`` maps an old
module path onto the module that now holds it, so code written against 0.1 keeps running and
is told where the module went. Names imported from ``servofunnel`` itself never moved.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from types import ModuleType

__all__ = ["MOVED", "install"]

#: Old module path -> new module path (prefixes: ``servofunnel.bench.plant`` follows
#: ``servofunnel.bench``).
MOVED: dict[str, str] = {
    "servofunnel.compiled": "servofunnel.core.kernels",
    "servofunnel.blocks": "servofunnel.core.blocks",
    "servofunnel.model": "servofunnel.core.model",
    "servofunnel.sympy_input": "servofunnel.core.sympy_input",
    "servofunnel.normal_form": "servofunnel.core.normal_form",
    "servofunnel.reference": "servofunnel.core.reference",
    "servofunnel.control": "servofunnel.core.protocols",
    "servofunnel.combined": "servofunnel.core.twodof",
    "servofunnel.feedback": "servofunnel.core.feedback",
    "servofunnel.feedforward": "servofunnel.core.feedforward",
    "servofunnel.systems": "servofunnel.core.systems",
    "servofunnel.bench": "servofunnel.sim.bench",
    "servofunnel.results": "servofunnel.sim.results",
    "servofunnel.metrics": "servofunnel.sim.metrics",
    "servofunnel.io": "servofunnel.sim.files",
    "servofunnel.experiments.config": "servofunnel.config.schema",
    "servofunnel.findings": "servofunnel.paper.findings",
    "servofunnel.reproduce": "servofunnel.paper.reproduce",
    "servofunnel.plots": "servofunnel.paper.figures",
    "servofunnel.report": "servofunnel.paper.report",
    "servofunnel.rt.cli": "servofunnel.cli.rt",
    "servofunnel.studies.cli": "servofunnel.cli.studies",
}


def _target(name: str) -> str | None:
    for old in sorted(MOVED, key=len, reverse=True):
        if name == old or name.startswith(old + "."):
            return MOVED[old] + name[len(old) :]
    return None


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, old: str, new: str) -> None:
        self.old, self.new = old, new

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        warnings.warn(
            f"{self.old} moved to {self.new}; the old path will be removed in a later release",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(self.new)

    def exec_module(self, module: ModuleType) -> None:  # the target is already executed
        pass


class _LegacyFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        new = _target(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(fullname, new))


def install() -> None:
    """Put the finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _LegacyFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _LegacyFinder())  # before the path finders: an old
        # submodule path (servofunnel.bench.presets) must not load a second copy of the module
