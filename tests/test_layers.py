"""The layer rule, checked on the imports of every module of the package.

``docs/architecture.md`` states it: a module imports only from its own layer or below, and
the import graph between modules has no cycle. Both are read off the source with ``ast``
(module-level and function-level imports alike), so a lazy import cannot hide a breach.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

import servofunnel

PKG = Path(servofunnel.__file__).parent

#: Layer of each top-level part of the package (the table in docs/architecture.md).
LAYERS = {
    "errors": 0,
    "_lazy": 0,
    "_legacy": 0,
    "core": 1,
    "sim": 2,
    "config": 3,
    "experiments": 4,
    "rt": 5,
    "studies": 5,
    "export": 5,
    "ident": 5,
    "paper": 6,
    "cli": 7,
}

#: Third-party packages each layer must not import at all (module- or function-level).
FORBIDDEN = {
    1: {"matplotlib", "pyarrow", "pandas", "dask", "distributed", "socket", "tomllib"},
    2: {"dask", "distributed", "socket"},
    3: {"casadi", "scipy", "matplotlib", "pyarrow", "pandas", "dask"},
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _resolve(module: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(name: str) -> list[tuple[str, int]]:
    """(imported module, line) for every import in module ``name``; names that are
    submodules (``from pkg import mod``) count as that submodule."""
    path = MODULES[name]
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    found: list[tuple[str, int]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(name, is_pkg, node)
            for a in node.names:
                sub = f"{target}.{a.name}"
                found.append((sub if sub in MODULES else target, node.lineno))
    return found


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "servofunnel":
        return None
    if len(parts) == 1:
        return 99  # the top namespace: re-exports only, imported by nobody inside
    return LAYERS[parts[1]]


def test_every_part_of_the_package_has_a_layer():
    tops = {n.split(".")[1] for n in MODULES if n.count(".") >= 1}
    assert tops <= set(LAYERS), f"parts without a layer: {sorted(tops - set(LAYERS))}"


@pytest.mark.parametrize("name", [n for n in MODULES if n != "servofunnel"])
def test_a_module_imports_only_from_its_layer_or_below(name):
    own = _layer(name)
    bad = []
    for target, line in _imports(name):
        layer = _layer(target)
        if layer is None:
            top = target.split(".")[0]
            if top in FORBIDDEN.get(own, set()):
                bad.append(f"line {line}: {target} (not allowed in layer {own})")
        elif layer > own:
            bad.append(f"line {line}: {target} (layer {layer} > {own})")
    assert not bad, f"{name} (layer {own}) imports upwards:\n" + "\n".join(bad)


def test_the_import_graph_has_no_cycle():
    graph = {
        n: sorted({t for t, _ in _imports(n) if t in MODULES and t != n and t != "servofunnel"})
        for n in MODULES
    }
    # Tarjan's strongly connected components: any component of size > 1 is a cycle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]
    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)
