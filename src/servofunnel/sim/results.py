"""The result of one run: sampled signals, status, events and metadata.

One job: :class:`Result`, the one result type of every runner, and its files (Parquet +
JSON, CSV, MATLAB, figures on request); the atomic writing itself is in
:mod:`~servofunnel.sim.files`.

A :class:`Result` holds the logged signals of a run on its sample grid ``t_k`` (see the
sampling semantics in ``docs/architecture.md``), the run's ``status`` (``"ok"`` or the kind
of the event that ended it), the :class:`Event` list, and free-form ``meta`` data
(the resolved config, a description of the bench, package versions, ...).

On disk a run is a directory::

    run_dir/timeseries.parquet   column "t", then one column per scalar signal; a vector
                                 signal "q" of width k is stored as "q[0]" ... "q[k-1]"
    run_dir/run.json             status, events, metrics, config, versions, signals, meta
    run_dir/_COMPLETE            written last (see :mod:`servofunnel.sim.files`)

Every file is written atomically. :meth:`Result.load` restores the signals bitwise (Parquet
stores float64 values exactly). JSON has no NaN/inf tokens: non-finite numbers in
``metrics`` and event ``values`` are written as ``null`` and read back as NaN (so the sign
of an infinity is not preserved); in ``meta``, ``null`` stays ``None``.
"""

from __future__ import annotations

import functools
import importlib.metadata
import json
import math
import os
import platform
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from servofunnel.sim.files import (
    atomic_writer,
    check_complete,
    clear_complete,
    jsonable,
    mark_complete,
    write_json_atomic,
    write_parquet_atomic,
)
from servofunnel.sim.metrics import check_time_grid, paper_metrics

__all__ = [
    "EVENT_KINDS",
    "Event",
    "MetricWindowWarning",
    "Result",
    "ResultError",
    "collect_versions",
    "decimate",
    "read_run_json",
]

EVENT_KINDS: tuple[str, ...] = (
    "left_funnel",
    "reentered_funnel",
    "diverged",
    "newton_failed",
    "nonfinite",
    "watchdog",
)
"""Event kinds used by servofunnel's runners (other non-empty kinds are allowed)."""

TIMESERIES_FILE = "timeseries.parquet"
RUN_FILE = "run.json"
RUN_FILES: tuple[str, ...] = (TIMESERIES_FILE, RUN_FILE)
"""The files :meth:`Result.save` writes (the completion marker lists them)."""
_FORMAT = "servofunnel-run"
_FORMAT_VERSION = 1


class ResultError(ValueError):
    """An inconsistent result (shapes, names, status) or an unreadable run directory."""


class MetricWindowWarning(UserWarning):
    """A metric window holds fewer than 2 samples of the run, so its metrics are NaN."""


def _event_value(key: str, value: Any) -> Any:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    if value is None:  # a non-finite number that went through JSON
        return float("nan")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ResultError(
            f"Event.values[{key!r}]: must be a number, a string or a sequence of numbers, "
            f"got {type(value).__name__}"
        ) from exc
    return tuple(float(v) for v in arr.ravel())


@dataclass(frozen=True)
class Event:
    """Something that happened during a run (usually what ended it).

    Attributes
    ----------
    t : float
        Time of the event (the sample instant at which it was detected).
    kind : str
        What happened, e.g. ``"left_funnel"``, ``"diverged"``, ``"newton_failed"``,
        ``"nonfinite"``, ``"watchdog"`` (see :data:`EVENT_KINDS`); any non-empty string
        other than ``"ok"``.
    message : str
        One human-readable line.
    values : dict
        Numbers at the event (e.g. ``{"e": 0.31, "psi": 0.3}``): numbers, strings, or
        sequences of numbers (stored as tuples of floats).
    """

    t: float
    kind: str
    message: str = ""
    values: Mapping[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or not self.kind or self.kind == "ok":
            raise ResultError(
                f"Event.kind: must be a non-empty string other than 'ok', got {self.kind!r}"
            )
        if not isinstance(self.message, str):
            raise ResultError(f"Event.message: must be a string, got {type(self.message).__name__}")
        object.__setattr__(self, "t", float(self.t) if self.t is not None else math.nan)
        values = {str(k): _event_value(str(k), v) for k, v in dict(self.values).items()}
        object.__setattr__(self, "values", values)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (non-finite numbers as ``None``).

        Returns
        -------
        dict
            Keys ``t``, ``kind``, ``message``, ``values``.
        """
        return jsonable(
            {"t": self.t, "kind": self.kind, "message": self.message, "values": self.values}
        )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Event:
        """Inverse of :meth:`to_dict` (``None`` numbers become NaN).

        Parameters
        ----------
        data : mapping
            With keys ``t``, ``kind`` and optionally ``message``, ``values``.

        Returns
        -------
        Event
        """
        values = {}
        for k, v in dict(data.get("values") or {}).items():
            if isinstance(v, list):
                v = [math.nan if x is None else x for x in v]
            values[k] = v
        return cls(t=data["t"], kind=data["kind"], message=data.get("message", ""), values=values)


def collect_versions() -> dict[str, str]:
    """Versions of Python, the platform and the numerical packages a run depends on.

    Returns
    -------
    dict
        ``python``, ``platform``, and ``numpy``, ``scipy``, ``casadi``, ``pyarrow``,
        ``pandas``, ``servofunnel`` (``"not installed"`` where a package is missing).
    """
    return dict(_versions())


@functools.cache
def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("numpy", "scipy", "casadi", "pyarrow", "pandas", "servofunnel"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def read_run_json(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a run directory's ``run.json`` as a JSON object, or say in one line why not.

    Parameters
    ----------
    directory : str or os.PathLike
        A run directory.

    Returns
    -------
    dict

    Raises
    ------
    ResultError
        If the file is missing, not a regular file, unreadable, not UTF-8, not JSON, or
        not a JSON object.
    """
    f = Path(directory) / RUN_FILE
    try:
        raw = f.read_bytes()
    except FileNotFoundError:
        raise ResultError(f"{Path(directory)}: not a run directory (no {RUN_FILE})") from None
    except IsADirectoryError:
        raise ResultError(f"{f}: is a directory, not a file") from None
    except OSError as exc:
        raise ResultError(f"{f}: cannot read ({exc.strerror or exc})") from None
    if not raw.strip():
        raise ResultError(f"{f}: empty (the run was interrupted before writing it)")
    try:
        run = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ResultError(f"{f}: not UTF-8 text (corrupt or binary)") from None
    except ValueError as exc:
        raise ResultError(f"{f}: not valid JSON ({exc})") from None
    if not isinstance(run, dict):
        raise ResultError(f"{f}: must hold a JSON object, got {type(run).__name__}")
    return run


def _matlab_name(name: str) -> str:
    var = "".join(c if (c.isascii() and c.isalnum()) or c == "_" else "_" for c in name)
    if not var[:1].isalpha():
        var = "s" + var
    return var[:63]


def _json_number(v: Any) -> float:
    return math.nan if v is None else float(v)


def decimate(t: np.ndarray, x: np.ndarray, max_points: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """Min-max decimation for drawing: keeps each bin's extremes, so chattering stays visible.

    Parameters
    ----------
    t : numpy.ndarray, shape (N,)
        Sample instants.
    x : numpy.ndarray, shape (N,)
        Signal.
    max_points : int
        Upper bound on the points returned (>= 4).

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        The kept instants and values, in time order (the input itself if ``N <= max_points``).
    """
    n = t.size
    if n <= max_points:
        return t, x
    k = math.ceil(2 * n / max(4, max_points))
    m = n // k
    xb = x[: m * k].reshape(m, k)
    base = np.arange(m) * k
    with np.errstate(invalid="ignore"):
        i_min = base + np.nanargmin(np.where(np.isnan(xb), np.inf, xb), axis=1)
        i_max = base + np.nanargmax(np.where(np.isnan(xb), -np.inf, xb), axis=1)
    idx = np.unique(np.concatenate([i_min, i_max, np.arange(m * k, n), [0, n - 1]]))
    return t[idx], x[idx]


_VALID_NAMES: set[tuple[type, str]] = set()  # (class, name) pairs _check_name accepted


class Result:
    """Sampled signals of one run with status, events and metadata.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample instants, finite and strictly increasing (``N`` may be 0).
    signals : mapping of str to array_like
        Signal name -> values of shape ``(N,)`` (scalar) or ``(N, k)`` (vector, ``k >= 1``),
        of a numeric or boolean dtype. Names are non-empty strings without ``[``, ``]``
        (used for vector columns), other than ``t`` and the :class:`Result` attributes,
        so ``res.name`` always means the signal where ``name`` is an identifier (dotted
        names such as ``plant.q`` are reached with ``res["plant.q"]``). The arrays are
        copied and made read-only (see ``copy``).
    status : str
        ``"ok"``, or the ``kind`` of one of ``events`` (the event that ended the run).
    events : iterable of Event
        Events of the run, in time order.
    meta : mapping, optional
        Free-form, JSON-serialisable metadata. Keys with a meaning here: ``config`` (the
        resolved configuration), ``versions`` (see :func:`collect_versions`),
        ``transient`` and ``stationary`` (metric windows, pairs of seconds).
    copy : bool
        ``True`` (default): keep read-only copies of ``t`` and the signals. ``False``:
        keep read-only *views* of the given arrays (no copy; e.g. rows of the simulator's
        signal-major log); the caller hands them over and must not write to them (or to
        the buffers they view) afterwards.

    Raises
    ------
    ResultError
        If a shape, name, dtype or the status is inconsistent.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.linspace(0.0, 1.0, 11)
    >>> res = Result(t, {"u": np.ones(11), "e": 0.1 * t})
    >>> res.u.shape, res["e"][-1], res.names
    ((11,), 0.1, ('u', 'e'))
    """

    def __init__(
        self,
        t: np.ndarray,
        signals: Mapping[str, np.ndarray],
        status: str = "ok",
        events: Iterable[Event] = (),
        meta: Mapping[str, Any] | None = None,
        *,
        copy: bool = True,
    ) -> None:
        tt = check_time_grid(t, ResultError)
        tt = np.array(tt, dtype=np.float64, copy=True) if copy else tt.view()
        tt.setflags(write=False)
        n = tt.size
        sig: dict[str, np.ndarray] = {}
        for name, values in signals.items():
            self._check_name(name)
            arr = np.array(values, copy=True) if copy else np.asarray(values).view()
            if arr.dtype.kind not in "biuf":
                raise ResultError(
                    f"signals[{name!r}]: must be numeric or boolean, got dtype {arr.dtype}"
                )
            bad_width = arr.ndim == 2 and arr.shape[1] < 1
            if arr.ndim not in (1, 2) or arr.shape[0] != n or bad_width:
                raise ResultError(
                    f"signals[{name!r}]: must have shape ({n},) or ({n}, k) with k >= 1, "
                    f"got {arr.shape}"
                )
            arr.setflags(write=False)
            sig[name] = arr
        evs = list(events)
        for ev in evs:
            if not isinstance(ev, Event):
                raise ResultError(f"events: must contain Event objects, got {type(ev).__name__}")
        kinds = [ev.kind for ev in evs]
        if not isinstance(status, str) or (status != "ok" and status not in kinds):
            raise ResultError(
                f"status: must be 'ok' or the kind of one of the events "
                f"({', '.join(repr(k) for k in kinds) or 'none'}), got {status!r}"
            )
        self._t = tt
        self._signals = sig
        self._status = status
        self._events = tuple(evs)
        self._meta = dict(meta or {})

    # -- names and access -------------------------------------------------------------

    @classmethod
    def _check_name(cls, name: Any) -> None:
        if isinstance(name, str) and (cls, name) in _VALID_NAMES:
            return
        if not isinstance(name, str) or not name.strip() or any(c in name for c in "[]\n"):
            raise ResultError(
                f"signal name: must be a non-empty string without '[', ']' or newlines, "
                f"got {name!r}"
            )
        if name == "t" or (name.isidentifier() and hasattr(cls, name)):
            raise ResultError(
                f"signal name {name!r}: clashes with a Result attribute; choose another name"
            )
        if len(_VALID_NAMES) < 4096:
            _VALID_NAMES.add((cls, name))

    @property
    def t(self) -> np.ndarray:
        """Sample instants, shape ``(N,)`` (read-only)."""
        return self._t

    @property
    def signals(self) -> dict[str, np.ndarray]:
        """Signal name -> read-only array ``(N,)`` or ``(N, k)`` (a new dict each call)."""
        return dict(self._signals)

    @property
    def status(self) -> str:
        """``"ok"`` or the kind of the event that ended the run."""
        return self._status

    @property
    def events(self) -> tuple[Event, ...]:
        """The run's events."""
        return self._events

    @property
    def meta(self) -> dict[str, Any]:
        """Metadata (the dict itself; changes are kept)."""
        return self._meta

    @property
    def names(self) -> tuple[str, ...]:
        """Signal names, in insertion order."""
        return tuple(self._signals)

    def __len__(self) -> int:
        return int(self._t.size)

    def __contains__(self, name: object) -> bool:
        return name in self._signals

    def __getitem__(self, name: str) -> np.ndarray:
        if name == "t":
            return self._t
        try:
            return self._signals[name]
        except KeyError:
            raise KeyError(
                f"no signal {name!r} (signals: {', '.join(self._signals) or 'none'})"
            ) from None

    def channels(self, name: str) -> np.ndarray:
        """A signal as ``(N, k)``, also for one channel: the shape of the model layer.

        ``res[name]`` keeps a single channel one-dimensional, ``(N,)``; ``channels``
        always returns ``(N, k)``, the shape of ``FeedforwardTrajectory.u`` and of
        ``reference(t)`` for an array ``t``, so ``res.channels("u") - traj.u`` is
        ``(N, m)`` (where ``res["u"] - traj.u`` would broadcast to ``(N, N)``).

        Parameters
        ----------
        name : str
            A signal name, or ``"t"``.

        Returns
        -------
        numpy.ndarray, shape (N, k)
            A read-only view of the stored array (no copy).

        Raises
        ------
        KeyError
            If there is no such signal (the message lists the signals).
        """
        arr = self[name]
        return arr[:, np.newaxis] if arr.ndim == 1 else arr

    def __getattr__(self, name: str) -> np.ndarray:
        signals = self.__dict__.get("_signals")
        if signals is not None and name in signals:
            return signals[name]
        raise AttributeError(
            f"Result has no attribute or signal {name!r} "
            f"(signals: {', '.join(signals or ()) or 'none'})"
        )

    def __repr__(self) -> str:
        span = f"[{self._t[0]:g}, {self._t[-1]:g}] s" if self._t.size else "empty"
        return (
            f"Result(status={self._status!r}, N={self._t.size}, t={span}, "
            f"signals=[{', '.join(self._signals)}], events={len(self._events)})"
        )

    # -- derived ----------------------------------------------------------------------

    def metrics(self) -> dict[str, float]:
        """The paper's metrics of signals ``u`` and ``e`` (:func:`.metrics.paper_metrics`).

        Returns
        -------
        dict
            ``u_sum_t``, ``e_sum_t``, ``sigma2_u_s``, ``e_sum_s``. The windows are
            ``meta["transient"]`` and ``meta["stationary"]`` if present (the simulator
            derives them from the run, :func:`.metrics.run_windows`), else the paper's
            ``[0, 10]`` and ``[10, 15]`` s. A window with fewer than 2 samples gives NaN
            metrics and a :class:`MetricWindowWarning`.

        Raises
        ------
        KeyError
            If the result has no signal ``u`` or ``e``.
        """
        for name in ("u", "e"):
            if name not in self._signals:
                raise KeyError(f"metrics need signal {name!r} (signals: {', '.join(self.names)})")
        windows = {"transient": (0.0, 10.0), "stationary": (10.0, 15.0)}
        for w in windows:
            if self._meta.get(w) is not None:
                windows[w] = tuple(self._meta[w])
        for w, (a, b) in windows.items():
            n = int(np.count_nonzero((self._t >= a) & (self._t <= b)))
            if n < 2:
                span = f"[{self._t[0]:g}, {self._t[-1]:g}] s" if len(self) else "no samples"
                warnings.warn(
                    f"metrics: the {w} window [{a:g}, {b:g}] s holds {n} sample(s) of this "
                    f"run ({span}): its metrics are NaN",
                    MetricWindowWarning,
                    stacklevel=2,
                )
        return paper_metrics(self._t, self._signals["u"], self._signals["e"], **windows)

    def _columns(self) -> dict[str, np.ndarray]:
        cols: dict[str, np.ndarray] = {"t": self._t}
        for name, arr in self._signals.items():
            if arr.ndim == 1:
                cols[name] = arr
            else:
                for i in range(arr.shape[1]):
                    cols[f"{name}[{i}]"] = arr[:, i]
        return cols

    def to_pandas(self) -> Any:
        """The signals as a :class:`pandas.DataFrame`.

        Returns
        -------
        pandas.DataFrame
            Column ``t``, then one column per scalar signal; a vector signal ``q`` of width
            ``k`` becomes columns ``q[0]`` ... ``q[k-1]``. Default integer index.
        """
        import pandas as pd

        return pd.DataFrame({k: np.array(v) for k, v in self._columns().items()})

    def truncate(self, k: int) -> Result:
        """The first ``k`` samples of the run.

        Parameters
        ----------
        k : int
            Number of samples to keep, ``0 <= k <= N``.

        Returns
        -------
        Result
            A new result with ``t[:k]`` and every signal cut to ``k`` samples. Status,
            events and meta are kept unchanged (they describe why the run ended, which may
            be after the last kept sample).

        Raises
        ------
        ResultError
            If ``k`` is out of range.
        """
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= len(self):
            raise ResultError(f"k: must be an integer in [0, {len(self)}], got {k!r}")
        return Result(
            self._t[:k],
            {n: a[:k] for n, a in self._signals.items()},
            status=self._status,
            events=self._events,
            meta=self._meta,
        )

    # -- files ------------------------------------------------------------------------

    def _run_json(self) -> dict[str, Any]:
        meta = dict(self._meta)
        config = meta.pop("config", None)
        versions = meta.pop("versions", None) or collect_versions()
        try:
            with warnings.catch_warnings():  # an empty window is stored as null metrics
                warnings.simplefilter("ignore", MetricWindowWarning)
                metrics = self.metrics()
        except KeyError:
            metrics = {}
        return {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "status": self._status,
            "events": [ev.to_dict() for ev in self._events],
            "metrics": metrics,
            "config": config,
            "versions": versions,
            "n_samples": len(self),
            "signals": {
                name: {
                    "width": None if a.ndim == 1 else int(a.shape[1]),
                    "dtype": a.dtype.str,
                }
                for name, a in self._signals.items()
            },
            "meta": meta,
        }

    def save(self, directory: str | os.PathLike[str], *, complete: bool = True) -> Path:
        """Write the run to a directory (created if needed; existing files are replaced).

        Parameters
        ----------
        directory : str or os.PathLike
            The run directory.
        complete : bool
            Write the ``_COMPLETE`` marker at the end (default). Pass False when more
            files (e.g. a figure) follow, and call :func:`servofunnel.sim.files.mark_complete`
            with :data:`RUN_FILES` and those files after the last one.

        Returns
        -------
        pathlib.Path
            The directory, containing ``timeseries.parquet``, ``run.json`` and, written
            last, the ``_COMPLETE`` marker (if ``complete``) listing the two with their sizes
            and SHA-256 digests. Any old marker is removed before the first file is
            rewritten.

        Notes
        -----
        ``run.json`` holds ``status``, ``events``, ``metrics`` (empty if there is no ``u``
        or ``e`` signal), ``config`` (``meta["config"]``), ``versions``
        (``meta["versions"]`` or, if absent, :func:`collect_versions` at save time),
        ``signals`` (width and dtype of each signal) and the remaining ``meta``.
        Non-finite numbers are written as ``null``.
        """
        import pyarrow as pa

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        clear_complete(d)
        table = pa.table({k: pa.array(np.ascontiguousarray(v)) for k, v in self._columns().items()})
        write_parquet_atomic(table, d / TIMESERIES_FILE)
        write_json_atomic(self._run_json(), d / RUN_FILE)
        if complete:
            mark_complete(d, RUN_FILES)
        return d

    @classmethod
    def load(cls, directory: str | os.PathLike[str], *, require_complete: bool = True) -> Result:
        """Read a run directory written by :meth:`save`.

        Parameters
        ----------
        directory : str or os.PathLike
            The run directory.
        require_complete : bool
            Refuse directories without a valid ``_COMPLETE`` marker (default).

        Returns
        -------
        Result
            Signals bitwise equal to the saved ones; ``meta`` with ``config`` and
            ``versions`` put back (tuples in meta come back as lists).

        Raises
        ------
        ResultError
            If the directory is incomplete, or its files are missing or inconsistent.
        """
        import pyarrow.parquet as pq

        d = Path(directory)
        why = check_complete(d) if require_complete else None
        if why is not None:
            raise ResultError(f"{d}: not a complete run directory: {why}")
        run = read_run_json(d)
        try:
            table = pq.read_table(d / TIMESERIES_FILE)
        except (OSError, ValueError) as exc:
            raise ResultError(f"{d / TIMESERIES_FILE}: cannot read ({exc})") from exc
        try:
            return cls._from_files(d, run, table)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            if isinstance(exc, ResultError):
                raise
            raise ResultError(
                f"{d / RUN_FILE}: inconsistent with the format ({exc.__class__.__name__}: {exc})"
            ) from None

    @classmethod
    def _from_files(cls, d: Path, run: dict[str, Any], table: Any) -> Result:
        if run.get("format") != _FORMAT or run.get("format_version") != _FORMAT_VERSION:
            raise ResultError(
                f"{d / RUN_FILE}: format: expected {_FORMAT!r} version {_FORMAT_VERSION}, "
                f"got {run.get('format')!r} version {run.get('format_version')!r}"
            )
        columns = {name: table.column(name).to_numpy() for name in table.column_names}
        if "t" not in columns:
            raise ResultError(f"{d / TIMESERIES_FILE}: no column 't'")
        signals: dict[str, np.ndarray] = {}
        for name, spec in run["signals"].items():
            width = spec["width"]
            try:
                if width is None:
                    arr = columns.pop(name)
                else:
                    arr = np.column_stack([columns.pop(f"{name}[{i}]") for i in range(width)])
                    arr = arr.reshape(len(columns["t"]), width)
            except KeyError as exc:
                raise ResultError(
                    f"{d / TIMESERIES_FILE}: column {exc.args[0]!r} of signal {name!r} missing"
                ) from None
            signals[name] = arr.astype(np.dtype(spec["dtype"]), copy=False)
        t = columns.pop("t")
        if columns:
            raise ResultError(
                f"{d / TIMESERIES_FILE}: columns not described in {RUN_FILE}: {', '.join(columns)}"
            )
        meta = dict(run.get("meta") or {})
        if run.get("config") is not None:
            meta["config"] = run["config"]
        meta["versions"] = run.get("versions")
        events = [Event.from_dict(ev) for ev in run.get("events", [])]
        return cls(t, signals, status=run["status"], events=events, meta=meta)

    @staticmethod
    def load_metrics(directory: str | os.PathLike[str]) -> dict[str, float]:
        """The metrics stored in ``run.json`` without reading the time series.

        Parameters
        ----------
        directory : str or os.PathLike
            A run directory written by :meth:`save`.

        Returns
        -------
        dict
            Metric name -> float (``null`` read back as NaN).
        """
        run = read_run_json(directory)
        metrics = run.get("metrics") or {}
        if not isinstance(metrics, dict):
            raise ResultError(f"{Path(directory) / RUN_FILE}: metrics: must be an object")
        try:
            return {str(k): _json_number(v) for k, v in metrics.items()}
        except (TypeError, ValueError):
            raise ResultError(
                f"{Path(directory) / RUN_FILE}: metrics: must map names to numbers"
            ) from None

    def to_csv(self, path: str | os.PathLike[str]) -> None:
        """Write the signals as CSV (columns as :meth:`to_pandas`), atomically.

        Parameters
        ----------
        path : str or os.PathLike
            The target file. Floats are written with round-trip precision.
        """
        text = self.to_pandas().to_csv(index=False, lineterminator="\n", float_format="%.17g")
        with atomic_writer(path, "w") as fh:
            fh.write(text)

    def to_mat(self, path: str | os.PathLike[str]) -> None:
        """Write a MATLAB ``.mat`` file (``scipy.io.savemat``), atomically.

        Parameters
        ----------
        path : str or os.PathLike
            The target file.

        Notes
        -----
        Variables: ``t`` (column vector), one variable per signal (``N x 1`` or ``N x k``),
        ``status`` (string) and ``events`` (struct with fields ``t``, ``kind``,
        ``message``). Characters not allowed in MATLAB names are replaced by ``_``
        (``plant.q`` -> ``plant_q``).

        Raises
        ------
        ResultError
            If two signal names map to the same MATLAB name.
        """
        from scipy.io import savemat

        data: dict[str, Any] = {"t": self._t.reshape(-1, 1)}
        for name, arr in self._signals.items():
            var = _matlab_name(name)
            if var in data or var in ("status", "events"):
                raise ResultError(
                    f"to_mat: signal {name!r} maps to the MATLAB name {var!r}, which is taken"
                )
            data[var] = arr.reshape(len(self), -1)
        data["status"] = self._status
        data["events"] = {
            "t": np.array([ev.t for ev in self._events], dtype=float).reshape(-1, 1),
            "kind": np.array([ev.kind for ev in self._events], dtype=object).reshape(-1, 1),
            "message": np.array([ev.message for ev in self._events], dtype=object).reshape(-1, 1),
        }
        with atomic_writer(path, "wb") as fh:
            savemat(fh, data, oned_as="column")

    # -- plotting ---------------------------------------------------------------------

    _DEFAULT_PANELS: tuple[tuple[str, tuple[str, ...]], ...] = (
        ("input", ("u", "u_ffw", "u_fb")),
        ("output", ("y", "y_true", "y_ref")),
        ("error", ("e",)),
    )

    def plot(
        self,
        axes: Sequence[Any] | None = None,
        signals: Sequence[Sequence[str]] | None = None,
    ) -> Any:
        """Plot the run in stacked panels sharing the time axis.

        Parameters
        ----------
        axes : sequence of matplotlib.axes.Axes, optional
            One axes per panel; created (stacked, shared x) if not given.
        signals : sequence of sequences of str, optional
            Signal names per panel. Default: three panels, input (``u``, with ``u_ffw``
            and ``u_fb`` if present), output (``y``, ``y_true``, ``y_ref`` where present),
            error (``e``). Whenever a panel shows ``e`` and the result has ``psi``, the
            funnel ``±psi`` is drawn. Event times are marked with vertical lines.

        Returns
        -------
        matplotlib.figure.Figure
            The figure holding the axes.

        Raises
        ------
        KeyError
            If an explicitly requested signal does not exist.
        ValueError
            If the number of axes differs from the number of panels.
        """
        import matplotlib.pyplot as plt

        if signals is None:
            panels = [
                (label, [n for n in names if n in self._signals])
                for label, names in self._DEFAULT_PANELS
            ]
        else:
            panels = []
            for names in signals:
                names = [names] if isinstance(names, str) else list(names)
                for n in names:
                    self[n]
                panels.append((", ".join(names), names))
        if axes is None:
            fig, ax_arr = plt.subplots(
                len(panels), 1, sharex=True, squeeze=False, figsize=(8, 2.4 * len(panels))
            )
            ax_list = list(ax_arr[:, 0])
        else:
            ax_list = list(axes)
            if len(ax_list) != len(panels):
                raise ValueError(f"axes: expected {len(panels)} axes, got {len(ax_list)}")
            fig = ax_list[0].figure
        t = self._t
        for ax, (label, names) in zip(ax_list, panels):
            for name in names:
                arr = self._signals[name]
                if arr.ndim == 1:
                    ax.plot(*decimate(t, arr), label=name)
                else:
                    for i in range(arr.shape[1]):
                        ax.plot(*decimate(t, arr[:, i]), label=f"{name}[{i}]")
            if "e" in names and "psi" in self._signals:
                tp, psi = decimate(t, self._signals["psi"].reshape(len(self), -1)[:, 0])
                ax.fill_between(tp, -psi, psi, color="0.85", zorder=0, label="±psi")
                ax.plot(tp, psi, color="0.4", lw=0.8)
                ax.plot(tp, -psi, color="0.4", lw=0.8)
            for ev in self._events:
                ax.axvline(ev.t, color="tab:red", ls="--", lw=0.8)
            ax.set_ylabel(label)
            if names:
                ax.legend(loc="best", fontsize="small")
            ax.grid(True, alpha=0.3)
        ax_list[-1].set_xlabel("t [s]")
        title = f"status: {self._status}"
        if self._events:
            title += "; " + "; ".join(f"{ev.kind} at t = {ev.t:g} s" for ev in self._events)
        ax_list[0].set_title(title, fontsize="small")
        return fig
