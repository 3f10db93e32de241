"""The results of a study on disk: a Parquet dataset, compacted as it grows.

Layout of a study directory::

    DIR/study.json                  the study (its file, axes, columns), the plan's run ids
    DIR/parts/part-*.parquet        one file per finished batch, each written atomically
    DIR/parts/merged-L<n>-*.parquet parts merged by compaction (level n)
    DIR/damaged/                    unreadable parts moved aside by a resume
    DIR/.lock                       held by the one process writing the study

Every file has the same columns: ``run_id``, one column per labelled axis (its labels),
one per varied path (the value of that field in the run's config; ``null`` where the run
has no such field), ``status``, the four metrics, ``t_left_funnel``, ``t_end``,
``t_event``, ``error``, ``wall_time``, ``cpu_time``, ``worker``. A file is complete or
absent (temporary files are renamed into place), so after any interruption the runs in
the store are exactly the runs in its files, and a restart computes the missing ones only.

**Compaction.** Whenever :data:`FANOUT` files of one level exist, they are merged into one
file of the next level (written atomically first, the merged files removed after), so a
study of any size has at most about ``FANOUT`` files per level and resume and report open a
few dozen files, not one per batch. A crash between writing a merged file and removing its
sources leaves rows twice; readers keep the first copy of a run id.

**Damage.** Files are written with Parquet page checksums. A file that cannot be read (a
truncated copy, flipped bytes) is named in :attr:`StudyStore.damaged`; a resume
(:meth:`StudyStore.done_ids` with ``repair=True``) moves it to ``DIR/damaged/`` and its
runs count as not done, so they are computed again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from servofunnel.errors import UserError
from servofunnel.sim.files import write_json_atomic, write_parquet_atomic
from servofunnel.sim.metrics import PAPER_METRICS as METRICS

__all__ = ["FANOUT", "MANIFEST", "OUTCOME_COLUMNS", "StudyStore"]

FANOUT = 32
"""Files of one level merged into one of the next level by compaction."""

MANIFEST = "study.json"
OUTCOME_COLUMNS: tuple[str, ...] = ("status", *METRICS, "t_left_funnel", "t_end", "t_event",
                                    "error", "wall_time", "cpu_time", "worker")
"""Columns every part has after the varied values."""

_FORMAT = "servofunnel-study"
_FILE = re.compile(r"^(?:part|merged-L(?P<level>[0-9]+))-[0-9]+-[0-9a-f]+\.parquet$")
_WRITE = {"write_page_checksum": True}


def _arrow_type(values: Iterable[Any]) -> Any:
    import pyarrow as pa

    vals = [v for v in values if v is not None]
    if not vals:
        return pa.float64()
    if all(isinstance(v, bool) for v in vals):
        return pa.bool_()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return pa.int64()
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return pa.float64()
    if all(isinstance(v, list) for v in vals):
        return pa.list_(pa.float64())
    return pa.string()


def _coerce(v: Any, typ: Any) -> Any:
    import pyarrow as pa

    if v is None:
        return None
    if typ == pa.float64():
        return float(v)
    if typ == pa.string() and not isinstance(v, str):
        return json.dumps(v)
    return v


class StudyStore:
    """A study's result directory.

    Parameters
    ----------
    directory : str or os.PathLike
        The directory (created by :meth:`start`).
    """

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.dir = Path(directory)
        self.parts_dir = self.dir / "parts"
        self._schema: Any = None
        self._value_cols: tuple[str, ...] = ()
        self._label_cols: tuple[str, ...] = ()
        self.damaged: list[tuple[Path, str]] = []
        """Damaged files found by the last read: ``(path, reason)``."""

    # ------------------------------------------------------------------ writing
    def start(self, plan: Any) -> None:
        """Create the directory and write the manifest of ``plan``.

        Parameters
        ----------
        plan : Plan
            The expanded study (:func:`servofunnel.studies.plan.expand`).
        """
        import pyarrow as pa

        self.parts_dir.mkdir(parents=True, exist_ok=True)
        st = plan.study
        self._value_cols = tuple(plan.value_columns)
        self._label_cols = tuple(plan.label_columns)
        fields = [pa.field("run_id", pa.string())]
        fields += [pa.field(c, pa.string()) for c in self._label_cols]
        types = {c: _arrow_type(r.values.get(c) for r in plan.runs) for c in self._value_cols}
        fields += [pa.field(c, types[c]) for c in self._value_cols]
        fields += [pa.field("status", pa.string())]
        fields += [pa.field(c, pa.float64()) for c in (*METRICS, "t_left_funnel", "t_end",
                                                         "t_event")]
        fields += [pa.field("error", pa.string()), pa.field("wall_time", pa.float64()),
                   pa.field("cpu_time", pa.float64()), pa.field("worker", pa.string())]
        self._schema = pa.schema(fields)
        manifest = {
            "format": _FORMAT,
            "version": 1,
            "name": st.name,
            "description": st.description,
            "source": st.source,
            "base": st.base_label,
            "fixed": st.fixed,
            "grid": [{"name": ax.name, "paths": sorted({k for pt in ax.points for k in pt}),
                      "labels": list(ax.labels), "n": len(ax.points)} for ax in st.grid],
            "random": [{"path": d.path, "distribution": d.kind, **d.params} for d in st.random],
            "samples": st.samples,
            "repeats": st.repeats,
            "seed": st.seed,
            "value_columns": list(self._value_cols),
            "label_columns": list(self._label_cols),
            "column_types": {c: str(types[c]) for c in self._value_cols},
            "run_ids": plan.ids,
            "study_file": st.raw,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        write_json_atomic(manifest, self.dir / MANIFEST)

    def write_part(self, rows: Sequence[Mapping[str, Any]]) -> Path:
        """Write one finished batch as a new part file (atomically), then compact.

        Parameters
        ----------
        rows : sequence of mapping
            One record per run with every column of the dataset.

        Returns
        -------
        Path
            The part file (it may already be merged into a larger file on return).
        """
        import pyarrow as pa

        if self._schema is None:
            raise RuntimeError("StudyStore.write_part: call start(plan) first")
        cols = {}
        for f in self._schema:
            cols[f.name] = [_coerce(r.get(f.name), f.type) for r in rows]
        table = pa.Table.from_pydict(cols, schema=self._schema)
        path = self._write(table, "part", [r["run_id"] for r in rows])
        self.compact(min_files=FANOUT)
        return path

    def _write(self, table: Any, stem: str, ids: Sequence[str]) -> Path:
        digest = hashlib.sha256("".join(ids).encode()).hexdigest()[:12]
        path = self.parts_dir / f"{stem}-{time.time_ns():020d}-{digest}.parquet"
        write_parquet_atomic(table, path, **_WRITE)
        return path

    def _levels(self) -> dict[int, list[Path]]:
        levels: dict[int, list[Path]] = {}
        for f in self.part_files():
            levels.setdefault(_level(f), []).append(f)
        return levels

    def compact(self, *, min_files: int = 2) -> int:
        """Merge the files of each level once it holds ``min_files`` or more.

        Parameters
        ----------
        min_files : int
            Merge a level when it has at least this many files (:data:`FANOUT` while a
            study runs; 2 at its end, leaving one file per level).

        Returns
        -------
        int
            Files merged away.
        """
        merged = 0
        levels = self._levels()
        level = 0
        while level <= max(levels, default=0):
            files = levels.get(level, [])
            if len(files) >= max(2, min_files):
                target = level + 1
                out = self._merge(files, target)
                levels[level] = []
                if out is not None:
                    levels.setdefault(target, []).append(out)
                merged += len(files)
            level += 1
        return merged

    def _merge(self, files: list[Path], level: int) -> Path | None:
        import pyarrow as pa
        import pyarrow.compute as pc

        tables = []
        for f in files:
            t = self._read_file(f, None, repair=True)
            if t is not None:
                tables.append(t)
        if not tables:
            return None
        table = pa.concat_tables(tables, promote_options="permissive")
        ids = table.column("run_id")
        if len(pc.unique(ids)) != len(ids):  # a crash between a merge and its clean-up
            table = table.take(_first_indices(ids.to_pylist()))
        out = self._write(table, f"merged-L{level}", table.column("run_id").to_pylist()[:64])
        for f in files:
            with contextlib.suppress(FileNotFoundError):
                f.unlink()
        return out

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold ``DIR/.lock`` while writing: one writer per study directory.

        Yields
        ------
        None

        Raises
        ------
        UserError
            If another process holds the lock (it names its pid).
        """
        self.dir.mkdir(parents=True, exist_ok=True)
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock
            yield
            return
        fd = os.open(self.dir / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                raise UserError(f"{self.dir}: another process (pid {other}) is writing this "
                                "study; wait for it or stop it") from None
            except OSError:  # a file system without locks (some network mounts): go on
                yield
                return
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            try:
                yield
            finally:
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    # ------------------------------------------------------------------ reading
    def part_files(self) -> list[Path]:
        """The complete result files (parts and merged files).

        Returns
        -------
        list of Path
        """
        if not self.parts_dir.is_dir():
            return []
        return sorted(self.parts_dir / e.name for e in os.scandir(self.parts_dir)
                      if _FILE.match(e.name))

    def _read_file(self, f: Path, columns: list[str] | None, *, repair: bool) -> Any:
        """One file as a table, or None if it is damaged (recorded; moved if ``repair``)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            return pq.read_table(f, columns=columns, page_checksum_verification=True)
        except FileNotFoundError:
            raise
        except (pa.ArrowException, OSError, ValueError) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            where = f
            if repair:
                bad = self.dir / "damaged"
                bad.mkdir(exist_ok=True)
                where = bad / f.name
                os.replace(f, where)
            self.damaged.append((where, reason))
            return None

    def _read_all(self, columns: list[str] | None, *, repair: bool) -> list[Any]:
        for attempt in range(3):  # a file may be merged away by a writer while we read
            self.damaged = []
            try:
                tables = [self._read_file(f, columns, repair=repair) for f in self.part_files()]
                return [t for t in tables if t is not None]
            except FileNotFoundError:
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")  # pragma: no cover

    def done_ids(self, *, repair: bool = False) -> set[str]:
        """Run ids already in the store (finished, including failed runs).

        Parameters
        ----------
        repair : bool
            Move damaged files to ``DIR/damaged/`` (a resume does; their runs are then
            computed again). Either way they are listed in :attr:`damaged`.

        Returns
        -------
        set of str
        """
        out: set[str] = set()
        for t in self._read_all(["run_id"], repair=repair):
            out.update(t.column("run_id").to_pylist())
        return out

    def manifest(self) -> dict[str, Any]:
        """The study manifest (``study.json``).

        Returns
        -------
        dict

        Raises
        ------
        UserError
            If the directory is not a study directory.
        """
        f = self.dir / MANIFEST
        if not f.is_file():
            raise UserError(f"{self.dir}: not a study directory (no {MANIFEST})")
        try:
            data = json.loads(f.read_text())
        except (OSError, ValueError) as exc:  # truncated, garbage, not UTF-8, unreadable
            raise UserError(f"{f}: unreadable study manifest ({type(exc).__name__}: "
                            f"{str(exc)[:120]}); run the study again to rewrite it") from None
        if not isinstance(data, dict) or data.get("format") != _FORMAT:
            raise UserError(f"{f}: not a servofunnel study manifest")
        return data

    def read(self, *, current_only: bool = True) -> Any:
        """All results as a :class:`pandas.DataFrame` (one row per run).

        Parameters
        ----------
        current_only : bool
            Keep only the runs of the current plan (the manifest's run ids); rows of an
            earlier, different version of the study in the same directory are dropped.

        Returns
        -------
        pandas.DataFrame
        """
        import numpy as np
        import pandas as pd
        import pyarrow as pa

        man = self.manifest()
        tables = self._read_all(None, repair=False)
        if not tables:
            return pd.DataFrame(columns=["run_id", *man["label_columns"], *man["value_columns"],
                                         *OUTCOME_COLUMNS])
        table = pa.concat_tables(tables, promote_options="permissive")
        df = table.to_pandas()
        df = df.drop_duplicates("run_id", keep="first")
        if current_only:
            order = pd.Series(range(len(man["run_ids"])), index=man["run_ids"])
            pos = df["run_id"].map(order)
            df = df[pos.notna().to_numpy()]
            df = df.iloc[np.argsort(pos.dropna().to_numpy(), kind="stable")]
        return df.reset_index(drop=True)


def _level(f: Path) -> int:
    m = _FILE.match(f.name)
    return int(m["level"]) if m and m["level"] else 0


def _first_indices(ids: list[str]) -> list[int]:
    seen: dict[str, int] = {}
    for i, r in enumerate(ids):
        seen.setdefault(r, i)
    return list(seen.values())
