"""Studies at scale: parameter sweeps and Monte-Carlo runs of experiments.

A *study file* (TOML) names a base experiment and axes (grids over any experiment field,
random draws for model and bench uncertainty, repeats over noise seeds);
:func:`run_study` expands it into runs, computes them in batches on local processes or on
a Dask cluster, and writes a Parquet dataset that survives interruptions
(:class:`StudyStore`); :func:`study_report` draws its figures.
``servofunnel study FILE --out DIR`` and ``servofunnel study-report DIR`` are the
command-line faces.
"""

from __future__ import annotations

from .execute import StudySummary, run_batch, run_study, simulate_cached
from .plan import Plan, RunSpec, expand
from .report import study_report
from .schema import Study, load_study
from .store import StudyStore

__all__ = [
    "Plan",
    "RunSpec",
    "Study",
    "StudyStore",
    "StudySummary",
    "expand",
    "load_study",
    "run_batch",
    "run_study",
    "simulate_cached",
    "study_report",
]
