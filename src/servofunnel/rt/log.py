"""A chunked run log that survives the process being killed.

Layout of a real-time run directory ``DIR``::

    DIR/log/header.json        columns, sampling period, static metadata (written first)
    DIR/log/part-000000.npy    rows 0 .. chunk-1 (float64, one column per header entry)
    DIR/log/part-000001.npy    ...
    DIR/run.json               status, events, counters; rewritten at every chunk, so
                               ``servofunnel show DIR`` works while running and after a kill
    DIR/timeseries.parquet     written at a clean close (with run.json in the
    DIR/_COMPLETE              :class:`~servofunnel.sim.results.Result` format, then _COMPLETE)

Rows are collected in a ring of preallocated arrays. With ``background=True`` (the
real-time loops) a full chunk is handed to a **writer thread** and the control thread
goes on filling the next array of the ring: no file is written and nothing is
``fsync``-ed on the control thread. The writer writes the chunk to a temporary file,
renames it atomically to its part name (a part is either absent or complete) and then
rewrites ``run.json`` (atomic, with ``fsync``). A ``SIGKILL`` therefore loses the rows of
the unfinished chunk plus, at most, the one chunk whose write was under way (a few
milliseconds after its hand-over); when the writer falls behind by the whole ring the
control thread waits for it rather than drop rows. While the run lasts, the interpreter's
thread switch interval is lowered to 0.1 ms so that the writer never holds the GIL for
long against the control thread.

:func:`load_log` reads either form back as a :class:`~servofunnel.sim.results.Result`: the
complete directory through :meth:`Result.load`, an interrupted one from its parts, with
an ``incomplete`` event saying where the log ends.
"""

from __future__ import annotations

import json
import os
import queue
import sys
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.sim.files import is_complete, jsonable, write_json_atomic
from servofunnel.sim.results import Event, Result, ResultError

__all__ = ["ChunkLog", "load_log", "rows_to_result"]

_HEADER = "header.json"
_LOG_DIR = "log"
_FORMAT = "servofunnel-rt-log"


class ChunkLog:
    """Rows of float64 values written in atomically renamed chunks.

    Parameters
    ----------
    directory : str or os.PathLike
        The run directory (created; an existing log in it is replaced).
    columns : sequence of str
        Column names; vector signals as ``name[i]`` (the first column should be ``t``).
    chunk : int
        Rows per part file (>= 1).
    meta : mapping, optional
        Static JSON-serialisable metadata (e.g. ``config``, ``role``, ``dt``).
    background : bool
        Write full chunks on a writer thread (see the module docstring).
    ring : int
        Number of preallocated chunk arrays (>= 2) when ``background``.

    Attributes
    ----------
    buf : numpy.ndarray, shape (chunk, len(columns))
        The current chunk; the writer fills row :attr:`i` and calls :meth:`commit`.
    i : int
        Next row of :attr:`buf`.
    rows : int
        Rows written to part files so far.
    committed : int
        Rows committed so far (written or not).
    counters : dict
        Free-form counters written to ``run.json`` with every chunk.
    events : list of Event
        Events so far.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        columns: Sequence[str],
        *,
        chunk: int = 1000,
        meta: Mapping[str, Any] | None = None,
        background: bool = False,
        ring: int = 4,
    ):
        if isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1:
            raise ValueError(f"chunk: must be an integer >= 1 (rows per part), got {chunk!r}")
        self.dir = Path(directory)
        self.log_dir = self.dir / _LOG_DIR
        self.log_dir.mkdir(parents=True, exist_ok=True)
        stale = [self.dir / "_COMPLETE", self.dir / "timeseries.parquet"]
        for f in [*self.log_dir.glob("part-*.npy"), *stale]:
            f.unlink(missing_ok=True)
        self.columns = tuple(columns)
        self.index = {c: j for j, c in enumerate(self.columns)}
        self.chunk = int(chunk)
        if isinstance(ring, bool) or int(ring) != ring or ring < 2:
            raise ValueError(f"ring: must be an integer >= 2 (chunk arrays), got {ring!r}")
        self._ring = [np.zeros((self.chunk, len(self.columns)))]
        self.buf = self._ring[0]
        self.i = 0
        self.rows = 0
        self.committed = 0
        self.parts = 0
        self.meta = dict(meta or {})
        self.counters: dict[str, Any] = {}
        self.events: list[Event] = []
        self.status = "running"
        self.closed = False
        write_json_atomic(
            {
                "format": _FORMAT,
                "format_version": 1,
                "columns": list(self.columns),
                "chunk": self.chunk,
                "meta": jsonable(self.meta),
            },
            self.log_dir / _HEADER,
        )
        self._write_run_json()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        if background:
            self._ring += [np.zeros_like(self.buf) for _ in range(int(ring) - 1)]
            self._free: queue.SimpleQueue = queue.SimpleQueue()
            for b in self._ring[1:]:
                self._free.put(b)
            self._todo: queue.SimpleQueue = queue.SimpleQueue()
            self._switch = sys.getswitchinterval()
            sys.setswitchinterval(1e-4)
            self._thread = threading.Thread(target=self._writer, name="rt-log-writer", daemon=True)
            self._thread.start()

    @property
    def threads(self) -> tuple[int, ...]:
        """Native thread ids of the writer thread (empty without one)."""
        t = self._thread
        return (t.native_id,) if t is not None and t.native_id is not None else ()

    def _writer(self) -> None:
        while True:
            item = self._todo.get()
            if item is None:
                return
            buf, rows = item
            try:
                self._write_part(buf, rows)
            except BaseException as exc:  # reported by close(); the loop goes on
                self._error = exc
            self._free.put(buf)

    def _write_part(self, buf: np.ndarray, rows: int) -> None:
        name = self.log_dir / f"part-{self.parts:06d}.npy"
        tmp = self.log_dir / f".part-{self.parts:06d}.npy.tmp"
        with open(tmp, "wb") as fh:
            np.lib.format.write_array(fh, buf[:rows], allow_pickle=False)
        os.replace(tmp, name)
        self.parts += 1
        self.rows += rows
        self._write_run_json()

    def commit(self) -> bool:
        """Finish row :attr:`i`; write the chunk if it is full.

        Returns
        -------
        bool
            Whether a chunk was written (the caller may record the time it took).
        """
        self.i += 1
        self.committed += 1
        if self.i == self.chunk:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Write the rows collected so far as the next part (nothing if there are none).

        With a writer thread the chunk is handed over and the next array of the ring is
        used; the caller never waits for the disk unless the whole ring is being written.
        """
        if self.i == 0:
            return
        rows, self.i = self.i, 0
        if self._thread is None:
            self._write_part(self.buf, rows)
            return
        self._todo.put((self.buf, rows))
        self.buf = self._free.get()

    def _stop_writer(self) -> None:
        if self._thread is not None:
            self._todo.put(None)
            self._thread.join()
            self._thread = None
            sys.setswitchinterval(self._switch)
            if self._error is not None:
                raise OSError(f"{self.dir}: writing the log failed: {self._error}")

    def event(self, ev: Event) -> None:
        """Record an event (written to ``run.json`` with the next chunk and at close).

        Parameters
        ----------
        ev : Event
            The event.
        """
        self.events.append(ev)

    def _write_run_json(self) -> None:
        cfg = self.meta.get("config")
        write_json_atomic(
            {
                "format": _FORMAT,
                "status": self.status,
                "events": [e.to_dict() for e in self.events],
                "metrics": {},
                "config": cfg,
                "n_samples": self.rows,
                "meta": jsonable(
                    {k: v for k, v in self.meta.items() if k != "config"}
                    | {"counters": self.counters}
                ),
            },
            self.dir / "run.json",
        )

    def close(
        self,
        status: str = "ok",
        extra: Mapping[str, np.ndarray] | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> Result:
        """Write the last chunk and the complete run (timeseries.parquet, run.json).

        Parameters
        ----------
        status : str
            ``"ok"`` or the kind of one of :attr:`events`.
        extra : mapping, optional
            Additional per-row signals (same length as the log) to store in the result,
            e.g. derived timing.
        meta : mapping, optional
            Additional metadata for the result.

        Returns
        -------
        Result
            The whole run, as saved.
        """
        self.flush()
        self._stop_writer()
        self.status = status
        self._write_run_json()
        res = load_log(self.dir, extra=extra, meta=meta, status=status, events=self.events)
        res.save(self.dir)
        self.closed = True
        return res


def rows_to_result(
    data: np.ndarray,
    columns: Sequence[str],
    *,
    status: str = "ok",
    events: Sequence[Event] = (),
    meta: Mapping[str, Any] | None = None,
    extra: Mapping[str, np.ndarray] | None = None,
) -> Result:
    """Build a :class:`Result` from a row array whose first column is ``t``.

    Parameters
    ----------
    data : numpy.ndarray, shape (N, len(columns))
        The rows.
    columns : sequence of str
        Column names (``t`` first; ``name[i]`` for vector entries).
    status : str
        Result status.
    events : sequence of Event
        Result events.
    meta : mapping, optional
        Result metadata.
    extra : mapping, optional
        More signals of length ``N``.

    Returns
    -------
    Result
    """
    cols = list(columns)
    if not cols or cols[0] != "t":
        raise ResultError(f"columns: the first column must be 't', got {cols[:1]}")
    groups: dict[str, list[tuple[int, int]]] = {}
    for j, c in enumerate(cols[1:], start=1):
        if c.endswith("]") and "[" in c:
            base, idx = c[:-1].split("[", 1)
            groups.setdefault(base, []).append((int(idx), j))
        else:
            groups.setdefault(c, []).append((-1, j))
    signals: dict[str, np.ndarray] = {}
    for base, items in groups.items():
        if len(items) == 1 and items[0][0] == -1:
            signals[base] = data[:, items[0][1]]
        else:
            items.sort()
            signals[base] = data[:, [j for _, j in items]]
    for k, v in (extra or {}).items():
        signals[k] = np.asarray(v)
    return Result(data[:, 0], signals, status=status, events=list(events), meta=dict(meta or {}))


def load_log(
    directory: str | os.PathLike[str],
    *,
    extra: Mapping[str, np.ndarray] | None = None,
    meta: Mapping[str, Any] | None = None,
    status: str | None = None,
    events: Sequence[Event] | None = None,
) -> Result:
    """Read a real-time run directory, complete or interrupted, as a :class:`Result`.

    Parameters
    ----------
    directory : str or os.PathLike
        The run directory written by :class:`ChunkLog`.
    extra, meta, status, events : optional
        Used by :meth:`ChunkLog.close`; readers leave them out. Without ``status``, an
        interrupted run (no ``_COMPLETE``) gets status ``"incomplete"`` and an event saying
        how many rows were recovered.

    Returns
    -------
    Result
        All rows of all complete parts; ``meta`` holds the header's metadata and the
        counters of the last ``run.json``.

    Raises
    ------
    ResultError
        If the directory has no log header or a part does not match it.
    """
    d = Path(directory)
    if status is None and is_complete(d):
        return Result.load(d)
    try:
        header = json.loads((d / _LOG_DIR / _HEADER).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ResultError(f"{d}: not a real-time run directory ({exc})") from exc
    cols = header["columns"]
    parts = sorted((d / _LOG_DIR).glob("part-*.npy"))
    arrays = []
    for p in parts:
        a = np.load(p, allow_pickle=False)
        if a.ndim != 2 or a.shape[1] != len(cols):
            raise ResultError(
                f"{p}: shape {a.shape} does not match {len(cols)} columns of {_HEADER}"
            )
        arrays.append(a)
    data = np.concatenate(arrays) if arrays else np.zeros((0, len(cols)))
    run: dict[str, Any] = {}
    try:
        run = json.loads((d / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        pass
    m = dict(header.get("meta") or {})
    m.update((run.get("meta") or {}) if run.get("format") == _FORMAT else {})
    m.update(meta or {})
    if events is None:
        evs = (
            [Event.from_dict(e) for e in run.get("events", [])]
            if run.get("format") == _FORMAT
            else []
        )
    else:
        evs = list(events)
    if status is None:
        last_t = float(data[-1, 0]) if len(data) else float("nan")
        evs.append(
            Event(
                t=last_t,
                kind="incomplete",
                message=f"log ends after {len(data)} rows (t = {last_t:.6g} s): the process "
                "ended without closing it; rows of the unfinished chunk are lost",
            )
        )
        status = "incomplete"
    return rows_to_result(data, cols, status=status, events=evs, meta=m, extra=extra)
