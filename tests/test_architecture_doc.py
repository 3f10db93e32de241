"""``docs/architecture.md`` names every module of the package, and only modules that exist."""

from __future__ import annotations

import re
from pathlib import Path

import servofunnel

ROOT = Path(servofunnel.__file__).parent
DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"


def _modules() -> set[str]:
    return {str(p.relative_to(ROOT)) for p in ROOT.rglob("*.py")}


def test_the_architecture_names_every_module():
    text = DOC.read_text(encoding="utf-8")
    missing = sorted(m for m in _modules() if f"`{m}`" not in text)
    assert not missing, f"docs/architecture.md does not name: {missing}"


def test_the_architecture_names_no_module_that_does_not_exist():
    text = DOC.read_text(encoding="utf-8")
    named = set(re.findall(r"\| `([\w/]+\.py)` \|", text))
    assert named, "no module table found"
    assert not named - _modules(), sorted(named - _modules())


def test_every_top_level_folder_is_a_layer_of_the_table():
    text = DOC.read_text(encoding="utf-8")
    folders = {p.name for p in ROOT.iterdir() if p.is_dir() and not p.name.startswith("__")}
    missing = sorted(f for f in folders if f"`{f}/`" not in text)
    assert not missing, missing
