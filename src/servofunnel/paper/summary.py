"""What a reproduction produced: its rows, the sensitivity study, the summary, the CSV files."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from servofunnel.paper.findings import PAPER_RUNS, Cell, Finding, controller_type, exit_time
from servofunnel.sim.files import atomic_writer
from servofunnel.sim.metrics import PAPER_METRICS
from servofunnel.sim.results import Result

__all__ = [
    "METRIC_KEYS",
    "ReproduceSummary",
    "RunRow",
    "SensitivityStudy",
    "run_row",
    "write_metrics_csv",
    "write_sensitivity_csv",
]

METRIC_KEYS = PAPER_METRICS
"""The paper's four metrics, in the order of ``metrics.csv``."""


@dataclass(frozen=True)
class RunRow:
    """One row of ``metrics.csv``.

    Attributes
    ----------
    name, group, controller : str
        Experiment name, its group, ``feedforward``/``feedback``/``combined``.
    rate : float
        Control rate in Hz.
    status : str
        The run's status.
    metrics : dict
        The four metrics (:data:`METRIC_KEYS`).
    t_left_funnel : float or None
        When the error left the funnel, if it did.
    paper : bool
        Whether the run is one of the paper's (:data:`.findings.PAPER_RUNS`).
    wall : float
        Wall time of the run in its worker (simulation, files and per-run figure), s.
    """

    name: str
    group: str
    controller: str
    rate: float
    status: str
    metrics: dict[str, float]
    t_left_funnel: float | None
    paper: bool
    wall: float


@dataclass
class SensitivityStudy:
    """Finding verdicts with one bench value varied at a time.

    Attributes
    ----------
    rows : list of (str, value, bool)
        ``(parameter, value, is_default)`` per setting, grouped by parameter.
    finding_ids : list of str
        ``F1`` ... ``F6``.
    verdicts : list of list of bool
        ``verdicts[i][j]``: finding ``j`` holds at setting ``i``.
    evidence : list of list of str
        The evidence text behind each verdict.
    n_runs : int
        Simulations run for the study (the default settings reuse the main runs).
    wall : float
        Summed wall time of the study's tasks in the workers (simulations and the
        findings' evaluation), s.
    """

    rows: list[tuple[str, Any, bool]] = field(default_factory=list)
    finding_ids: list[str] = field(default_factory=list)
    verdicts: list[list[bool]] = field(default_factory=list)
    evidence: list[list[str]] = field(default_factory=list)
    n_runs: int = 0
    wall: float = 0.0

    def holds_at(self, finding_id: str) -> list[tuple[str, Any]]:
        """The settings ``(parameter, value)`` at which ``finding_id`` holds.

        Parameters
        ----------
        finding_id : str
            ``"F1"`` ... ``"F6"``.
        """
        j = self.finding_ids.index(finding_id)
        return [(p, v) for (p, v, _), row in zip(self.rows, self.verdicts) if row[j]]


@dataclass
class ReproduceSummary:
    """What :func:`reproduce` did.

    Attributes
    ----------
    out : Path
        Output directory.
    runs : list of RunRow
        One per experiment, in name order.
    findings : list of Finding
        F1 ... F14 on the main runs.
    cells : list of Cell
        The paper's table rebuilt from the runs.
    sensitivity : SensitivityStudy or None
        The study, if it was run.
    wall_main : float
        Wall time of the main runs (simulation, run files, per-run figures), s.
    sim_main : float
        Sum over the main runs of their wall time in the workers, s.
    wall_total : float
        Wall time of the whole call, s.
    jobs : int
        Worker processes used (1: in-process).
    files : list of Path
        Files written (besides the run directories).
    side : SideBySide or None
        The paper's runs on the documented and the shipped calibrated (or closest) bench,
        robust findings on both (:mod:`.benches`), if a calibration record is shipped.
    """

    out: Path
    runs: list[RunRow]
    findings: list[Finding]
    cells: list[Cell]
    sensitivity: SensitivityStudy | None
    wall_main: float
    sim_main: float
    wall_total: float
    jobs: int
    files: list[Path] = field(default_factory=list)
    side: Any = None


def run_row(name: str, res: Result, wall: float) -> RunRow:
    """The summary row of one run.

    Parameters
    ----------
    name : str
        The experiment's name (a run of the paper when it is in ``PAPER_RUNS``).
    res : Result
        Its result; ``meta`` supplies the group and the sampling rate.
    wall : float
        Wall time of the run, in s.

    Returns
    -------
    RunRow
        Group, controller type, control rate in Hz (NaN if unknown), status, the
        metrics, the time the error first left the funnel (``None`` if it never did or
        there is no funnel) and the wall time.
    """
    m = res.metrics()
    rate = float(res.meta.get("rate", (res.meta.get("config") or {}).get("rate", math.nan)))
    return RunRow(
        name=name,
        group=str(res.meta.get("group", "")),
        controller=controller_type(res),
        rate=rate,
        status=res.status,
        metrics={k: float(m[k]) for k in METRIC_KEYS},
        t_left_funnel=exit_time(res) if "psi" in res.names else None,
        paper=name in PAPER_RUNS,
        wall=wall,
    )


def _fnum(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else "nan"


def write_metrics_csv(rows: Sequence[RunRow], path: Path) -> Path:
    """Write ``metrics.csv`` (floats with round-trip precision; NaN as ``nan``).

    Parameters
    ----------
    rows : sequence of RunRow
        The runs.
    path : Path
        Target file (written atomically).

    Returns
    -------
    Path
    """
    with atomic_writer(path, "w") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(
            [
                "name",
                "group",
                "controller",
                "rate",
                "status",
                *METRIC_KEYS,
                "t_left_funnel",
                "paper",
            ]
        )
        for r in rows:
            w.writerow(
                [
                    r.name,
                    r.group,
                    r.controller,
                    _fnum(r.rate),
                    r.status,
                    *(_fnum(r.metrics[k]) for k in METRIC_KEYS),
                    "" if r.t_left_funnel is None else _fnum(r.t_left_funnel),
                    int(r.paper),
                ]
            )
    return path


def write_sensitivity_csv(study: SensitivityStudy, path: Path) -> Path:
    """Write the study's verdicts: one row per setting, one column per finding.

    Parameters
    ----------
    study : SensitivityStudy
        The sensitivity study's settings and verdicts.
    path : Path
        Target CSV file (written atomically); columns ``parameter, value, default`` and
        one ``holds``/``fails`` column per finding.

    Returns
    -------
    Path
        ``path``.
    """
    with atomic_writer(path, "w") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["parameter", "value", "default", *study.finding_ids])
        for (p, v, d), row in zip(study.rows, study.verdicts):
            w.writerow([p, v, int(d), *("holds" if x else "fails" for x in row)])
    return path
