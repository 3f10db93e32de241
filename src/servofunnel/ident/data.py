"""Recorded runs for identification: loading, sampling checks, valid segments, replay.

A :class:`Record` is one run on a uniform grid ``t_k = t_0 + k dt``: the command ``u_k``
(the controller's output, input units) and the measured output ``y_k``. Sources:

* a run directory of ``servofunnel run`` or ``servofunnel rt`` (signals ``u`` and ``y``;
  an interrupted real-time log is read from its parts);
* a CSV, ``.mat`` or Parquet file with named columns (default names ``t``, ``u``, ``y``;
  other names through ``columns``).

Checks, none of them silent: the time column must be increasing with one sampling period
(relative tolerance 1e-6); a step of a whole number of periods is a *gap* (the missing rows
become NaN rows); any other step is an error naming the time. Rows with a non-finite
command or output are *excluded*: the fit uses only the maximal runs of valid rows
(:func:`segments`), each with its own initial state, and reports every excluded stretch.
Nothing is interpolated.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.core.reference import Reference
from servofunnel.ident.params import IdentError
from servofunnel.sim.results import Result

__all__ = ["Record", "load_record", "replay", "segments"]

DEFAULT_COLUMNS = {"t": "t", "u": "u", "y": "y"}


@dataclass
class Record:
    """One recorded run on a uniform grid.

    Attributes
    ----------
    name : str
        A label (the file or directory name).
    dt : float
        Sampling period in s.
    t : numpy.ndarray
        ``(N,)`` sample instants (uniform; gap rows included).
    u, y : numpy.ndarray
        ``(N,)`` command and measured output; NaN where excluded.
    source : str
        Where it came from.
    notes : list of str
        What loading found (gaps, excluded rows).
    """

    name: str
    dt: float
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    source: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        """Number of samples (rows of the uniform grid)."""
        return int(self.t.size)


def _uniform(name: str, t: np.ndarray, u: np.ndarray, y: np.ndarray, source: str) -> Record:
    if t.size < 3:
        raise IdentError(f"{source}: needs at least 3 samples, got {t.size}")
    if not np.all(np.isfinite(t)):
        k = int(np.flatnonzero(~np.isfinite(t))[0])
        raise IdentError(f"{source}: time column is not finite at row {k}")
    dts = np.diff(t)
    if np.any(dts <= 0):
        k = int(np.flatnonzero(dts <= 0)[0])
        raise IdentError(
            f"{source}: time must increase; t[{k + 1}] = {t[k + 1]:.9g} s after "
            f"t[{k}] = {t[k]:.9g} s"
        )
    dt = float(np.median(dts))
    steps = dts / dt
    whole = np.round(steps)
    off = np.abs(steps - whole) > 1e-6 * np.maximum(whole, 1.0)
    if np.any(off):
        k = int(np.flatnonzero(off)[0])
        raise IdentError(
            f"{source}: non-uniform time: step {dts[k]:.9g} s at t = {t[k]:.9g} s is not a "
            f"multiple of the sampling period {dt:.9g} s"
        )
    idx = np.concatenate([[0], np.cumsum(whole.astype(np.int64))])
    n = int(idx[-1]) + 1
    notes = []
    U, Y = np.full(n, np.nan), np.full(n, np.nan)
    U[idx], Y[idx] = u, y
    for k in np.flatnonzero(whole > 1):
        notes.append(
            f"gap: {int(whole[k]) - 1} missing sample(s) after t = {t[k]:.6g} s (excluded)"
        )
    bad = ~(np.isfinite(U) | np.isnan(U)) | ~(np.isfinite(Y) | np.isnan(Y))
    U[bad], Y[bad] = np.nan, np.nan
    grid = t[0] + np.arange(n) * dt
    rec = Record(name=name, dt=dt, t=grid, u=U, y=Y, source=source, notes=notes)
    gap_rows = np.zeros(n, bool)
    for k in np.flatnonzero(whole > 1):
        gap_rows[idx[k] + 1 : idx[k + 1]] = True
    invalid = ~(np.isfinite(U) & np.isfinite(Y)) & ~gap_rows
    for a, b in _runs(invalid):
        notes.append(
            f"excluded: {b - a} row(s) with a non-finite command or output, "
            f"t = {grid[a]:.6g} .. {grid[b - 1]:.6g} s"
        )
    return rec


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of every maximal run of True in ``mask``."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _table_columns(data: dict[str, np.ndarray], columns: dict[str, str], source: str):
    out = []
    for role in ("t", "u", "y"):
        col = columns.get(role, DEFAULT_COLUMNS[role])
        if col not in data:
            raise IdentError(
                f"{source}: no column {col!r} for the {_ROLE[role]} (columns: "
                f"{', '.join(sorted(data))}); name it with --columns {role}=NAME"
            )
        out.append(np.asarray(data[col], dtype=float).reshape(-1))
    return out


_ROLE = {"t": "time", "u": "command", "y": "measured output"}


def _read_table(path: Path) -> dict[str, np.ndarray]:
    suffix = path.suffix.lower()
    if suffix == ".csv":
        import pandas as pd

        try:
            df = pd.read_csv(path)
        except Exception as exc:  # pandas raises many types for malformed files
            raise IdentError(f"{path}: not a readable CSV file ({exc})") from None
        return {str(c).strip(): pd.to_numeric(df[c], errors="coerce").to_numpy() for c in df}
    if suffix == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        return {n: table.column(n).to_numpy(zero_copy_only=False) for n in table.column_names}
    if suffix == ".mat":
        from scipy.io import loadmat

        raw = loadmat(path, squeeze_me=True)
        return {k: np.asarray(v, dtype=float) for k, v in raw.items() if not k.startswith("__")}
    raise IdentError(
        f"{path}: unknown file type {suffix!r} (accepted: run directory, .csv, .mat, .parquet)"
    )


def load_record(source: str | Path, columns: dict[str, str] | None = None) -> Record:
    """Load a run directory or a CSV / .mat / Parquet file as a :class:`Record`.

    Parameters
    ----------
    source : str or pathlib.Path
        A run directory (``run`` or ``rt``) or a table file.
    columns : dict, optional
        Column names for the roles ``t`` (time, s), ``u`` (command) and ``y`` (measured
        output) of a table file (default ``t``, ``u``, ``y``).

    Raises
    ------
    IdentError
        For a missing source or column, a vector signal, or non-uniform time.
    """
    p = Path(source)
    columns = dict(columns or {})
    if not p.exists():
        raise IdentError(f"{p}: no such run directory or file")
    if p.is_dir():
        if (p / "log").is_dir():
            from servofunnel.rt.log import load_log

            res = load_log(p)
        elif (p / "run.json").is_file():
            res = Result.load(p, require_complete=False)
        else:
            raise IdentError(f"{p}: not a run directory (no run.json or log/)")
        for s in ("u", "y"):
            if s not in res.names:
                raise IdentError(
                    f"{p}: the run has no signal {s!r} (signals: {', '.join(res.names)})"
                )
            if np.ndim(res[s]) != 1:
                raise IdentError(f"{p}: signal {s!r} is a vector; identification needs one input")
        u = np.asarray(res["u"], dtype=float)
        rt_applied = "u_bench" in res.names and np.ndim(res["u_bench"]) == 1
        if rt_applied:
            # a real-time log: row k's u_applied is what the bench applied over
            # [t_{k-1}, t_k) (held commands included), i.e. the command of sample k - 1
            ub = np.asarray(res["u_bench"], dtype=float)
            u = np.append(ub[1:], np.nan)
        rec = _uniform(p.name, np.asarray(res.t, float), u, res["y"], str(p))
        if rt_applied:
            rec.notes.append(
                "command: the bench's u_applied (held commands included); last row excluded"
            )
        if res.status not in ("ok", "completed"):
            rec.notes.append(f"run status: {res.status}")
        return rec
    t, u, y = _table_columns(_read_table(p), columns, str(p))
    if not t.size == u.size == y.size:
        raise IdentError(f"{p}: columns have different lengths ({t.size}, {u.size}, {y.size})")
    return _uniform(p.stem, t, u, y, str(p))


def applied_input(rec: Record, delay: int) -> np.ndarray:
    """The command acting over ``[t_k, t_{k+1})``: ``u_{k-d}``, 0 before the first sample.

    NaN where ``u_{k-d}`` is excluded.
    """
    ua = np.zeros(rec.n)
    if delay:
        ua[delay:] = rec.u[:-delay]
    else:
        ua[:] = rec.u
    return ua


def segments(rec: Record, delay: int, min_length: int) -> tuple[list[tuple[int, int]], list[str]]:
    """Maximal runs of rows where the output and the applied command are valid.

    Parameters
    ----------
    rec : Record
        The record.
    delay : int
        Transport delay in samples (shifts the command).
    min_length : int
        Shorter runs are excluded (reported).

    Returns
    -------
    segs : list of (start, stop)
        Row ranges ``[start, stop)``.
    notes : list of str
        Every run shorter than ``min_length`` that was left out.
    """
    ua = applied_input(rec, delay)
    ok = np.isfinite(rec.y) & np.isfinite(ua)
    segs, notes = [], []
    for a, b in _runs(ok):
        if b - a < min_length:
            notes.append(
                f"{rec.name}: excluded a valid stretch of {b - a} sample(s) at t = "
                f"{rec.t[a]:.6g} s (shorter than {min_length})"
            )
        else:
            segs.append((a, b))
    return segs, notes


class _Samples(Reference):
    """The recorded command as a signal: ``u(t_k) = u_k`` (NaN rows as 0), held between."""

    max_order = 0
    m = 1

    def __init__(self, rec: Record):
        self.values = np.nan_to_num(rec.u, nan=0.0)
        self.dt = rec.dt

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        # the simulator's grid starts at 0: row k of the record is sample k
        k = np.clip(np.floor(t / self.dt + 0.5).astype(np.int64), 0, self.values.size - 1)
        return self.values[k][:, None]


def replay(bench: Any, rec: Record, *, substeps: int | None = None) -> np.ndarray:
    """Simulate the exact (non-smooth) twin on the record's command, from rest at ``t_0``.

    Parameters
    ----------
    bench : Bench
        The twin (e.g. ``torsional_bench(**values)``).
    rec : Record
        The record whose command is replayed (excluded rows as 0).
    substeps : int, optional
        Plant substeps (default: the bench's).

    Returns
    -------
    numpy.ndarray
        ``(N,)`` simulated measurement (the bench's sensor chain with its noise seed 0
        switched off only if the bench has no noise); NaN after an early end.
    """
    from servofunnel.experiments.excitation import OpenLoopInput
    from servofunnel.sim.simulator import Simulator

    sim = Simulator(
        bench, OpenLoopInput(_Samples(rec)), 1.0 / rec.dt, substeps=substeps, divergence_limit=1e9
    )
    res = sim.run((rec.n - 1) * rec.dt, seed=0)
    out = np.full(rec.n, np.nan)
    y = np.asarray(res["y"], dtype=float).reshape(-1)
    out[: y.size] = y
    return out


def run_info(path: str | Path) -> dict[str, Any]:
    """``run.json`` of a run directory (empty dict for a table file or none)."""
    p = Path(path)
    f = p / "run.json"
    if p.is_dir() and f.is_file():
        try:
            return json.loads(f.read_text())
        except json.JSONDecodeError:
            return {}
    return {}
