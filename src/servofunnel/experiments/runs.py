"""Run directories: where ``servofunnel run`` writes, how it replaces, what ``show`` reads.

Policy of ``run --out DIR``
---------------------------
* ``DIR`` is checked **before** anything is simulated: it must be a non-empty path; if
  it exists it must be a directory that is empty or holds a previous run (only the files
  a run writes, :data:`RUN_DIR_FILES`, plus hidden temporaries); no path component above
  it may be a file; its parent must be writable; the file names a run writes must not be
  directories inside it. Anything else is refused with one line naming ``DIR``.
* The new run is written into a hidden staging directory next to ``DIR``
  (``.NAME.PID.new``), marked complete there (the marker lists only the files this run
  wrote, with their SHA-256 digests), and then put in place: an atomic exchange with the
  previous run where the system offers one (Linux ``renameat2``), else two renames. So
  ``DIR`` is at every moment absent, the previous complete run, or the new complete run;
  a run killed while writing leaves only a staging directory, removed by the next run
  into the same parent.

``show DIR`` reads a run directory, a real-time log (by the CLI) or a paper reproduction
and reports its state; a corrupt or missing ``run.json`` is one line, never a traceback.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import math
import os
import shutil
import threading
from pathlib import Path
from typing import Any

from servofunnel.config.schema import ConfigError
from servofunnel.errors import UserError
from servofunnel.sim.files import (
    COMPLETE_MARKER,
    atomic_writer,
    check_complete,
    mark_complete,
    remove_stale_temporaries,
)
from servofunnel.sim.results import RUN_FILES, Result, ResultError, read_run_json

__all__ = [
    "DEFAULT_MAX_MEMORY",
    "FIGURE_FILE",
    "RUN_DIR_FILES",
    "check_disk",
    "check_memory",
    "estimate_run_size",
    "figure_lock",
    "forget_figure",
    "prepare_out",
    "reused_figure",
    "show_run",
    "write_run",
]

FIGURE_FILE = "figure.png"
RUN_DIR_FILES: tuple[str, ...] = (*RUN_FILES, FIGURE_FILE, COMPLETE_MARKER)
"""Every file ``servofunnel run`` may write into its directory."""

DEFAULT_MAX_MEMORY = 4 * 2**30
"""Bytes a run may take in memory by :func:`estimate_run_size` (4 GiB) unless raised."""

_COLUMNS_PER_SAMPLE = 32  # logged signals + exogenous data of a SISO bench, rounded up
_COPIES_IN_MEMORY = 4  # the log, the result's arrays, the Arrow table, the exogenous data


def estimate_run_size(cfg: dict) -> tuple[int, int]:
    """Rough memory and disk needs of a run, from its rate and duration.

    Parameters
    ----------
    cfg : dict
        A resolved experiment config.

    Returns
    -------
    (int, int)
        Bytes in memory and bytes on disk: ``N = round(duration * rate) + 1`` samples of
        32 float64 columns, held about 4 times in memory (log, result, Arrow table,
        exogenous data) and once on disk. The paper's files measure about 150 bytes per
        sample on disk (19 columns, compressed), below the estimate of 256.
    """
    n = round(float(cfg["duration"]) * float(cfg["rate"])) + 1
    disk = n * _COLUMNS_PER_SAMPLE * 8
    return disk * _COPIES_IN_MEMORY, disk


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def check_memory(cfg: dict, max_memory: float = DEFAULT_MAX_MEMORY) -> None:
    """Refuse a run whose memory estimate (:func:`estimate_run_size`) exceeds ``max_memory``.

    Parameters
    ----------
    cfg : dict
        A resolved experiment config.
    max_memory : float
        Bytes (``math.inf``: no limit).

    Raises
    ------
    ConfigError
        At ``duration``, with the estimate, the limit and how to raise it.
    """
    rate, duration = float(cfg["rate"]), float(cfg["duration"])
    memory, _ = estimate_run_size(cfg)
    if memory > max_memory:
        n = round(duration * rate) + 1
        raise ConfigError(
            "duration",
            f"rate x duration = {n} samples need about {_gib(memory)} of memory, above the "
            f"limit of {_gib(max_memory)} (shorten the run, lower the rate, or raise the limit: "
            "--max-memory GIB)",
        )


def _pid_of(name: str) -> int | None:
    parts = name.split(".")
    return int(parts[-2]) if len(parts) >= 4 and parts[-2].isdigit() else None


def _remove_stale_staging(parent: Path) -> None:
    """Remove staging directories of runs whose process is gone."""
    try:
        entries = list(parent.iterdir())
    except OSError:
        return
    for p in entries:
        if not (p.name.startswith(".") and p.name.endswith((".new", ".old"))):
            continue
        pid = _pid_of(p.name)
        if pid is None or pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
            continue  # a live run
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        shutil.rmtree(p, ignore_errors=True)


def prepare_out(out: str | os.PathLike[str]) -> Path:
    """Check that a run can be written to ``out`` (the ``--out`` policy above).

    Parameters
    ----------
    out : str or os.PathLike
        The run directory.

    Returns
    -------
    pathlib.Path
        ``out`` as an absolute path; its parent exists afterwards (created if needed).

    Raises
    ------
    UserError
        One line naming ``out`` and what is wrong.
    """
    if isinstance(out, str) and not out.strip():
        raise UserError("--out: must name a directory, got an empty string")
    target = Path(os.path.abspath(os.fspath(out)))
    label = os.fspath(out)
    if target.is_symlink():  # write where the link points (the link itself stays)
        target = Path(os.path.realpath(target))
    for anc in reversed(target.parents):
        if anc.exists() and not anc.is_dir():
            raise UserError(f"--out {label}: {anc} is a file, not a directory")
    if target.exists() or target.is_symlink():
        if not target.is_dir():
            raise UserError(f"--out {label}: exists and is not a directory")
        entries = sorted(p.name for p in target.iterdir() if not p.name.startswith("."))
        foreign = [n for n in entries if n not in RUN_DIR_FILES]
        if foreign:
            shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
            raise UserError(
                f"--out {label}: not empty and not a run directory (holds {shown}); "
                "choose a new or empty directory, or one a previous run wrote"
            )
        for n in RUN_DIR_FILES:
            if (target / n).is_dir():
                raise UserError(f"--out {label}: {n} is a directory; a run writes a file there")
        if not os.access(target, os.W_OK | os.X_OK):
            raise UserError(f"--out {label}: directory is not writable")
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {label}: cannot create {parent} ({exc.strerror})") from None
    try:  # a real write: catches read-only mounts, permissions, quota
        with atomic_writer(parent / f".{target.name}.probe", "wb") as fh:
            fh.write(b"probe")
        os.unlink(parent / f".{target.name}.probe")
    except OSError as exc:
        raise UserError(f"--out {label}: cannot write in {parent} ({exc.strerror})") from None
    return target


_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    rc = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def _publish(staging: Path, target: Path) -> None:
    """Put the complete ``staging`` directory at ``target``, replacing a previous run."""
    if not target.exists():
        os.rename(staging, target)
    elif _exchange(staging, target):
        shutil.rmtree(staging)  # now holds the previous run
    else:
        old = target.with_name(f".{target.name}.{os.getpid()}.old")
        os.rename(target, old)
        os.rename(staging, target)
        shutil.rmtree(old, ignore_errors=True)
    with contextlib.suppress(OSError):
        fd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def check_disk(target: Path, disk: int) -> None:
    """Refuse a run whose files (``disk`` bytes, twice while replacing) do not fit.

    Parameters
    ----------
    target : pathlib.Path
        The run directory (its parent exists).
    disk : int
        Estimated bytes of the run's files (:func:`estimate_run_size`).

    Raises
    ------
    UserError
        If the file system holding ``target`` has less than ``2 * disk`` bytes free.
    """
    free = shutil.disk_usage(target.parent).free
    if disk * 2 > free:
        raise UserError(
            f"--out {target}: the run needs about {disk / 2**20:.3g} MiB on disk (twice that "
            f"while it replaces a previous run), {free / 2**20:.3g} MiB are free"
        )


def write_run(res: Result, target: Path, *, name: str, figure: bool = True) -> None:
    """Write ``res`` as a complete run directory at ``target``, replacing a previous run.

    Parameters
    ----------
    res : Result
        The run.
    target : pathlib.Path
        From :func:`prepare_out`.
    name : str
        The run's name (figure title).
    figure : bool
        Also draw ``figure.png``.
    """
    _remove_stale_staging(target.parent)
    staging = target.with_name(f".{target.name}.{os.getpid()}.new")
    shutil.rmtree(staging, ignore_errors=True)
    try:
        res.save(staging, complete=False)
        files = list(RUN_FILES)
        if figure:
            _draw(res, name, staging / FIGURE_FILE)
            files.append(FIGURE_FILE)
        mark_complete(staging, files)
        _publish(staging, target)
    except OSError as exc:  # disk full, quota, permissions changed meanwhile
        shutil.rmtree(staging, ignore_errors=True)
        raise UserError(
            f"--out {target}: writing the run failed ({exc.strerror or exc}); "
            "any previous run there is unchanged"
        ) from None
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


_FIGURE_DPI = 110
_PNG_OPTIONS: dict[str, Any] = {"pil_kwargs": {"compress_level": 1}}
"""zlib level 1: the same pixels as the default level 6, about 15 % larger files, half the
encoding time."""

figure_lock = threading.Lock()
"""Held while a reused figure is drawn and saved (one thread at a time per process)."""
_figures: dict[tuple[Any, ...], Any] = {}
"""This process's reused figures, by key: see :func:`reused_figure`."""


def _clean_axes(fig: Any) -> None:
    """Remove every artist drawn on the axes, keeping the axes, their ticks and scales."""
    from matplotlib.transforms import Bbox

    if fig._suptitle is not None:
        fig._suptitle.set_text("")
    for ax in fig.axes:
        for art in (*ax.lines, *ax.collections, *ax.patches, *ax.texts, *ax.images):
            art.remove()
        if ax.legend_ is not None:
            ax.legend_.remove()
        ax.set_prop_cycle(None)
        ax.relim()
        # the limits of a new axes: an axes left without data keeps them, as a new one does
        ax.viewLim.set_points(Bbox.unit().get_points())
        ax.set_autoscalex_on(True)
        ax.set_autoscaley_on(True)
        ax.set_title("")
        ax.set_title("", loc="left")
        ax.set_title("", loc="right")
        ax.set_xlabel("")
        ax.set_ylabel("")


def reused_figure(key: str, figsize: tuple[float, float], nrows: int = 1) -> Any:
    """This process's figure for ``key``, emptied; a new one on the first call.

    A new figure costs about a third of drawing one (axes, their ticks and text objects are
    created, then laid out once more when drawn); emptying the previous one keeps all of
    that, and draws to the same pixels as a new figure from ``plt.subplots(nrows, 1,
    sharex=True, figsize=figsize)`` with the same content (tested for the run figure and
    the paper's figures). Built outside pyplot, so no ``plt.close("all")`` takes it away.
    The caller must be done with the figure the previous call returned: hold
    :data:`figure_lock` from this call until the figure is saved.

    Parameters
    ----------
    key : str
        Which figure (one per kind of plot and layout).
    figsize : tuple of float
        Width and height in inches.
    nrows : int
        Stacked axes sharing the x axis.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    full = (os.getpid(), key, tuple(figsize), nrows)
    fig = _figures.get(full)
    if fig is None:
        if any(k[0] != os.getpid() for k in _figures):
            _figures.clear()  # a forked child drops its parent's figures
        fig = Figure(figsize=figsize)
        FigureCanvasAgg(fig)
        fig.subplots(nrows, 1, sharex=True, squeeze=False)
        _figures[full] = fig
    else:
        _clean_axes(fig)
    return fig


def forget_figure(fig: Any = None) -> None:
    """Never reuse ``fig`` again (e.g. drawing on it failed half-way).

    Parameters
    ----------
    fig : matplotlib.figure.Figure, optional
        A figure from :func:`reused_figure`; default: every reused figure.
    """
    for k, f in list(_figures.items()):
        if fig is None or f is fig:
            del _figures[k]


def _draw(res: Result, name: str, path: str | os.PathLike[str]) -> None:
    """Write a run's ``figure.png`` (:meth:`Result.plot` titled ``name: status``), atomically.

    The figure and its axes are reused from the previous call in this process (emptied,
    then drawn by :meth:`Result.plot` on them): the pixels equal those of a new figure from
    :meth:`Result.plot`, for about 30 % less time per run.

    Parameters
    ----------
    res : Result
        The run.
    name : str
        The run's name (figure title).
    path : str or os.PathLike
        The PNG file to write.
    """
    panels = len(Result._DEFAULT_PANELS)
    with figure_lock:
        fig = reused_figure("run", (8, 2.4 * panels), panels)
        try:
            res.plot(axes=fig.axes)
            fig.suptitle(f"{name}: {res.status}")
            with atomic_writer(path) as fh:
                fig.savefig(fh, dpi=_FIGURE_DPI, format="png", **_PNG_OPTIONS)
        except BaseException:
            forget_figure(fig)  # half drawn: never reused
            raise


# ---------------------------------------------------------------------------- show


def _fmt(v: Any) -> str:
    if v is None:
        return "nan"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError
    return f"{v:.6g}" if math.isfinite(v) else str(v)


def _run_lines(d: Path, info: dict[str, Any]) -> list[str]:
    f = d / "run.json"
    config = info.get("config")
    name = (config.get("name") if isinstance(config, dict) else None) or d.name
    status = info.get("status")
    if not isinstance(status, str):
        raise UserError(f"{f}: status: must be a string, got {type(status).__name__}")
    why = check_complete(d)
    lines = [f"run: {name}", f"status: {status}" + ("" if why is None else f" (incomplete: {why})")]
    events = info.get("events", [])
    if not isinstance(events, list) or not all(isinstance(ev, dict) for ev in events):
        raise UserError(f"{f}: events: must be a list of objects")
    for ev in events:
        lines.append(f"event: {ev.get('kind')} at t = {ev.get('t')} s: {ev.get('message')}")
    metrics = info.get("metrics") or {}
    if not isinstance(metrics, dict):
        raise UserError(f"{f}: metrics: must be an object, got {type(metrics).__name__}")
    for k, v in metrics.items():
        try:
            lines.append(f"{k}: {_fmt(v)}")
        except TypeError:
            raise UserError(f"{f}: metrics.{k}: must be a number, got {v!r}") from None
    return lines


def _reproduction_lines(d: Path) -> list[str]:
    why = check_complete(d)
    state = "complete" if why is None else f"incomplete ({why})"
    lines = [f"reproduction: {d}", f"state: {state}"]
    runs = sorted(p for p in (d / "runs").iterdir() if p.is_dir() and not p.name.startswith("."))
    for p in runs:
        try:
            info = read_run_json(p)
            status = info.get("status") if isinstance(info.get("status"), str) else "?"
        except ResultError as exc:
            status = f"unreadable ({exc})"
        mark = "" if check_complete(p) is None else " (incomplete)"
        lines.append(f"  {p.name:28s} {status}{mark}")
    lines.append(f"runs: {len(runs)}")
    return lines


def show_run(directory: str | Path) -> str:
    """Status, events and metrics of a run directory (or a reproduction's state) as text.

    Stale temporary files of killed writers in the directory are removed first.

    Parameters
    ----------
    directory : str or pathlib.Path
        A directory written by :func:`run_experiment`, or a paper reproduction (a
        directory with ``runs/``; its state is its completion marker, written last).

    Returns
    -------
    str
        Lines ``run:``, ``status:`` (with ``(incomplete: why)`` if the completion marker
        is missing or a file does not match its size or SHA-256 digest), one ``event:``
        line per event, one line per metric.

    Raises
    ------
    UserError
        One line if the directory is missing, not a run directory, or its ``run.json`` is
        corrupt (not JSON, truncated, empty, binary, of wrong types, unreadable).
    """
    d = Path(directory)
    if not d.exists():
        raise UserError(f"{d}: no such directory")
    if not d.is_dir():
        raise UserError(f"{d}: not a directory")
    remove_stale_temporaries(d)
    if (d / "runs").is_dir() and not (d / "run.json").exists():
        return "\n".join(_reproduction_lines(d)) + "\n"
    try:
        info = read_run_json(d)
    except ResultError as exc:
        raise UserError(str(exc)) from None
    return "\n".join(_run_lines(d, info)) + "\n"
