"""Studies at scale: parameter sweeps and Monte-Carlo runs of experiments.

A *study file* (TOML) names a base experiment and axes (grids over any experiment field,
random draws for model and bench uncertainty, repeats over noise seeds);
:func:`run_study` expands it into runs, computes them in batches on local processes or on
a Dask cluster, and writes a Parquet dataset that survives interruptions
(:class:`StudyStore`); :func:`study_report` draws its figures. :func:`run_configs` runs a
list of experiment configs built in Python the same way.
``servofunnel study FILE --out DIR`` and ``servofunnel study-report DIR`` are the
command-line faces.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Plan": "plan",
    "RunSpec": "plan",
    "expand": "plan",
    "Study": "schema",
    "load_study": "schema",
    "StudyStore": "store",
    "StudySummary": "execute",
    "ClusterError": "backends",
    "plan_configs": "plan",
    "run_configs": "execute",
    "run_plan": "execute",
    "run_batch": "execute",
    "run_study": "execute",
    "simulate_cached": "execute",
    "study_report": "report",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    # Lazy: ``servofunnel.cli.studies`` (imported by the main CLI to build its parser)
    # must not pull in casadi and the simulator.
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
