"""The shipped experiment files: list them, find one, print one to copy."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from servofunnel.config.schema import load_toml
from servofunnel.errors import UserError

__all__ = ["experiment_path", "experiment_text", "list_experiments"]


def _data_dir():
    return resources.files("servofunnel.experiments") / "data"


def list_experiments() -> list[tuple[str, str]]:
    """Return ``(name, description)`` of every shipped experiment file, sorted."""
    out = []
    for f in sorted(_data_dir().iterdir(), key=lambda p: p.name):
        if f.name.endswith(".toml"):
            cfg = load_toml(Path(str(f)))
            out.append((f.name[:-5], str(cfg.get("description", ""))))
    return out


def experiment_path(name: str) -> Path:
    """Path of a shipped experiment file.

    Parameters
    ----------
    name : str
        A shipped experiment's name (with or without ``.toml``).

    Raises
    ------
    UserError
        If no such file ships, naming the ones that do.
    """
    stem = name[:-5] if name.endswith(".toml") else name
    f = _data_dir() / f"{stem}.toml"
    if not f.is_file():
        known = ", ".join(n for n, _ in list_experiments())
        raise UserError(f"experiment {name!r}: no such shipped file (known: {known})")
    return Path(str(f))


def experiment_text(name: str) -> str:
    """The text of a shipped experiment file, to copy and edit.

    Parameters
    ----------
    name : str
        A shipped experiment's name (with or without ``.toml``).
    """
    return experiment_path(name).read_text()
