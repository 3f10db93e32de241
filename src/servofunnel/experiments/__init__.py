"""Experiments: TOML configs, their validation, and building a run from them.

* :mod:`~servofunnel.config.schema` -- the generic, declarative schema framework
  (:class:`Field`, :class:`Section`, :class:`Variant`, :func:`validate`, overrides, TOML
  writing, Markdown reference);
* :mod:`~servofunnel.experiments.schema` -- the experiment file's schema built on it;
* :mod:`~servofunnel.experiments.build` -- from a validated file to a bench, a controller,
  a run and its files (registries by name; :mod:`~servofunnel.experiments.feedbacks` holds
  the feedback and funnel builders);
* :mod:`~servofunnel.experiments.custom` -- your own system: a ``[model]`` section and a
  bench composed in the file;
* :mod:`~servofunnel.experiments.runs` -- run directories: the ``--out`` policy, atomic
  replacement, ``show``, the memory and disk estimates;
* :mod:`~servofunnel.experiments.catalog` -- the shipped experiment files.

The config framework is imported eagerly (it is light); the names of ``build`` (which
pulls in the simulator and everything below it) are loaded on first access, so importing
:mod:`servofunnel.config.schema` stays cheap and free of import cycles.
"""

from __future__ import annotations

import importlib
from typing import Any

from servofunnel.config import schema as _schema
from servofunnel.config.schema import *  # noqa: F403  (re-exported: the schema framework)

_LAZY = {
    "EXPERIMENT": "schema",
    "Experiment": "build",
    "build_bench": "build",
    "build_controller": "build",
    "build_reference": "build",
    "check_experiment": "build",
    "estimate_run_size": "runs",
    "dump_experiment": "build",
    "experiment_path": "build",
    "experiment_text": "build",
    "list_experiments": "build",
    "load_experiment": "build",
    "run_experiment": "build",
    "show_run": "runs",
    "simulate_experiment": "build",
}

__all__ = [*_schema.__all__, *_LAZY]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
