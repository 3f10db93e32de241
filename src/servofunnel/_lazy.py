"""Lazy package exports: a package's public names, imported on first access.

Packages of the upper layers (the simulator, experiments, studies) keep their public
names in their ``__init__`` but load the modules behind them only when a name is used,
so that importing a light module (the config framework, the CLI's parser) does not pull
in CasADi and the simulator.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str, names: Mapping[str, str], namespace: dict[str, Any]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """Return ``(__getattr__, __dir__)`` for ``package`` exporting ``names`` lazily.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    names : mapping of str to str
        Public name -> module that defines it, relative to ``package`` (e.g. ``"plan"``)
        or absolute (``"servofunnel.sim.simulator"``).
    namespace : dict
        The package's ``globals()``; a loaded name is cached there.
    """

    def __getattr__(name: str) -> Any:
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        target = module if "." in module and not module.startswith(".") else f".{module}"
        value = getattr(importlib.import_module(target, package), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(names))

    return __getattr__, __dir__
