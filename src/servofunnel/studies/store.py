"""The results of a study on disk: a Parquet dataset, one part file per finished batch.

Layout of a study directory::

    DIR/study.json           the study (its file, axes, columns) and the plan's run ids
    DIR/parts/part-*.parquet one file per finished batch, each written atomically

Every part has the same columns: ``run_id``, one column per labelled axis (its labels),
one per varied path (the value of that field in the run's config; ``null`` where the run
has no such field), ``status``, the four metrics, ``t_left_funnel``, ``t_end``,
``t_event``, ``error``, ``wall_time``, ``cpu_time``, ``worker``. A part is complete or
absent (temporary files are renamed into place), so after any interruption the runs in the store are
exactly the runs in the part files, and a restart computes the missing ones only.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from servofunnel.errors import UserError
from servofunnel.sim.files import write_json_atomic, write_parquet_atomic
from servofunnel.sim.metrics import PAPER_METRICS as METRICS

__all__ = ["MANIFEST", "OUTCOME_COLUMNS", "StudyStore"]

MANIFEST = "study.json"
OUTCOME_COLUMNS: tuple[str, ...] = ("status", *METRICS, "t_left_funnel", "t_end", "t_event",
                                    "error", "wall_time", "cpu_time", "worker")
"""Columns every part has after the varied values."""

_FORMAT = "servofunnel-study"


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
        """Write one finished batch as a new part file (atomically).

        Parameters
        ----------
        rows : sequence of mapping
            One record per run with every column of the dataset.

        Returns
        -------
        Path
            The part file.
        """
        import pyarrow as pa

        if self._schema is None:
            raise RuntimeError("StudyStore.write_part: call start(plan) first")
        cols = {}
        for f in self._schema:
            cols[f.name] = [_coerce(r.get(f.name), f.type) for r in rows]
        table = pa.Table.from_pydict(cols, schema=self._schema)
        digest = hashlib.sha256("".join(r["run_id"] for r in rows).encode()).hexdigest()[:12]
        path = self.parts_dir / f"part-{time.time_ns():020d}-{digest}.parquet"
        write_parquet_atomic(table, path)
        return path

    # ------------------------------------------------------------------ reading
    def part_files(self) -> list[Path]:
        """The complete part files, oldest first.

        Returns
        -------
        list of Path
        """
        if not self.parts_dir.is_dir():
            return []
        return sorted(self.parts_dir.glob("part-*.parquet"))

    def done_ids(self) -> set[str]:
        """Run ids already in the store (finished, including failed runs).

        Returns
        -------
        set of str
        """
        import pyarrow.parquet as pq

        out: set[str] = set()
        for f in self.part_files():
            out.update(pq.read_table(f, columns=["run_id"]).column("run_id").to_pylist())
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
        data = json.loads(f.read_text())
        if data.get("format") != _FORMAT:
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
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq

        files = self.part_files()
        man = self.manifest()
        if not files:
            return pd.DataFrame(columns=["run_id", *man["label_columns"], *man["value_columns"],
                                         *OUTCOME_COLUMNS])
        tables = [pq.read_table(f) for f in files]
        table = pa.concat_tables(tables, promote_options="permissive")
        df = table.to_pandas()
        df = df.drop_duplicates("run_id", keep="first")
        if current_only:
            order = {rid: i for i, rid in enumerate(man["run_ids"])}
            df = df[df["run_id"].isin(order)]
            df = df.assign(_order=df["run_id"].map(order)).sort_values("_order")
            df = df.drop(columns="_order")
        return df.reset_index(drop=True)
