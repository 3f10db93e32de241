"""The paper's qualitative comparison table (feedforward only, feedback only, combined at 1
and 2 kHz), rebuilt from the runs: each cell a pure function of results.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from servofunnel.paper.evidence import (
    FB6_RUNS,
    PAPER_RUNS,
    _config,
    _end_time,
    _fmt_t,
    _get,
    _num,
    controller_type,
    exit_time,
    rate_of,
)
from servofunnel.sim.results import Result

__all__ = [
    "PAPER_TABLE",
    "TABLE_COLUMNS",
    "TABLE_RATES",
    "Cell",
    "compare_table",
]


@dataclass(frozen=True)
class Cell:
    """One cell of the paper's qualitative table rebuilt from the runs.

    Attributes
    ----------
    rate : str
        ``"2 kHz"`` or ``"1 kHz"``.
    column : str
        ``"feedforward only"``, ``"feedback only"`` or ``"combined"``.
    paper : str
        The paper's entry.
    observed : str
        What happened in the runs of this cell (statuses, exit times, stationary metrics).
    agreement : str
        ``"agrees"``, ``"disagrees"`` or ``"not testable"`` (with the reason in ``basis``).
    basis : str
        The criterion the agreement was decided by.
    runs : tuple of str
        The runs of this cell.
    """

    rate: str
    column: str
    paper: str
    observed: str
    agreement: str
    basis: str
    runs: tuple[str, ...] = field(default=())


PAPER_TABLE: dict[tuple[str, str], str] = {
    ("2 kHz", "feedforward only"): "access only via lookup table",
    ("2 kHz", "feedback only"): "stricter performance bounds possible compared to 1 kHz",
    ("2 kHz", "combined"): "robust application possible",
    ("1 kHz", "feedforward only"): "real-time computation possible",
    ("1 kHz", "feedback only"): "unstable for realistic performance bounds",
    ("1 kHz", "combined"): "robust application possible",
}
"""The paper's Table 'comparecontrollers' (verbatim entries)."""

TABLE_RATES: tuple[str, str] = ("2 kHz", "1 kHz")
TABLE_COLUMNS: tuple[str, str, str] = ("feedforward only", "feedback only", "combined")


# -- the qualitative table -----------------------------------------------------------------


def _cell_runs(results: Mapping[str, Result], rate: str, column: str) -> list[str]:
    want = {"feedforward only": "feedforward", "feedback only": "feedback", "combined": "combined"}[
        column
    ]
    hz = {"2 kHz": 2000.0, "1 kHz": 1000.0}[rate]
    return sorted(
        n for n, r in results.items() if controller_type(r) == want and abs(rate_of(r) - hz) < 1e-6
    )


def _describe(results: Mapping[str, Result], names: Sequence[str]) -> str:
    out = []
    for n in names:
        r = results[n]
        m = r.metrics()
        what = _fmt_t(exit_time(r)) if "psi" in r.names else f"status {r.status}"
        out.append(f"{n}: {what}, e_sum_s {_num(m['e_sum_s'])}, sigma2_u_s {_num(m['sigma2_u_s'])}")
    return "; ".join(out)


def compare_table(results: Mapping[str, Result]) -> list[Cell]:
    """The paper's qualitative table rebuilt from the runs (rows 2 kHz, 1 kHz).

    Each cell lists its runs (the paper's runs, :data:`PAPER_RUNS`, by controller structure
    and rate read from the results),
    what happened in them, and whether that agrees with the paper's entry:

    * feedforward only, 2 kHz: the paper's entry is about real-time computation on its
      hardware, which a simulation does not test ("not testable"); the cell reports which
      2 kHz run used a lookup table;
    * feedforward only, 1 kHz: agrees if every online feedforward run solved its
      servo-constraint step at every sample (no ``newton_failed`` event, status ``ok``);
    * feedback only, 2 kHz: agrees if the tight funnel P_fb6 was kept longer at 2 kHz
      than at 1 kHz;
    * feedback only, 1 kHz: agrees if ``fb_P6_1kHz`` left the funnel;
    * combined: agrees if the combined run at that rate kept the error in the funnel.

    Parameters
    ----------
    results : mapping of str to Result
        The runs, by shipped experiment name.

    Returns
    -------
    list of Cell
        Six cells, row by row.
    """
    results = {n: r for n, r in results.items() if n in PAPER_RUNS}
    cells = []
    for rate in TABLE_RATES:
        for column in TABLE_COLUMNS:
            names = _cell_runs(results, rate, column)
            paper = PAPER_TABLE[(rate, column)]
            observed = _describe(results, names) if names else "no run of this kind"
            if column == "feedforward only" and rate == "2 kHz":
                tables = [
                    n
                    for n, r in results.items()
                    if abs(rate_of(r) - 2000.0) < 1e-6
                    and ((_config(r).get("controller") or {}).get("feedforward") or {}).get("mode")
                    == "table"
                ]
                observed = (
                    "no feedforward-only run at 2 kHz (as in the paper); the 2 kHz feedforward "
                    "ran from "
                    "a lookup table in " + (", ".join(sorted(tables)) or "no run")
                )
                agreement, basis = (
                    "not testable",
                    (
                        "real-time computation time on the paper's hardware is not "
                        "modelled by a simulation"
                    ),
                )
            elif column == "feedforward only":
                failed = [
                    n
                    for n in names
                    if results[n].status != "ok"
                    or any(ev.kind == "newton_failed" for ev in results[n].events)
                ]
                agreement = "agrees" if names and not failed else "disagrees"
                basis = (
                    "the online servo-constraint step was solved at every sample of every run "
                    + ("" if not failed else f"except {', '.join(failed)} ")
                    + "(real-time timing itself is not tested)"
                )
            elif column == "feedback only":
                r1, r2 = (_get(results, n) for n in FB6_RUNS)
                e1, e2 = _end_time(r1), _end_time(r2)
                if rate == "2 kHz":
                    agreement = "agrees" if e2 > e1 else "disagrees"
                    basis = (
                        f"P_fb6 kept until t = {e2:.2f} s at 2 kHz vs {e1:.2f} s at 1 kHz "
                        "(agrees if longer at 2 kHz)"
                    )
                else:
                    t1 = exit_time(r1)
                    agreement = "agrees" if t1 is not None else "disagrees"
                    basis = f"{FB6_RUNS[0]} {_fmt_t(t1)} (agrees if it left the funnel)"
            else:
                t = [exit_time(results[n]) for n in names]
                agreement = "agrees" if names and all(x is None for x in t) else "disagrees"
                basis = "agrees if the combined run kept the error in the funnel"
            cells.append(Cell(rate, column, paper, observed, agreement, basis, tuple(names)))
    return cells
