"""Atomic file writing and run-directory completion markers.

Every file servofunnel writes (time series, run summaries, resolved configs) goes through
:func:`atomic_writer`: the data is written to a temporary file in the *same directory* as
the target, flushed and ``fsync``-ed, and then moved over the target with
:func:`os.replace` (atomic on POSIX and Windows for paths on one file system). A reader
therefore sees either the old file or the complete new one, never a partial file; if
writing fails, the temporary file is removed and any old file is left untouched.

A run directory holds several files. :func:`mark_complete` writes a ``_COMPLETE`` marker
*last*; it lists the files present with their sizes. :func:`is_complete` checks the
marker and the listed sizes, so a directory that was being written when the process died
(or whose files were rewritten after marking) never looks complete.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "COMPLETE_MARKER",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_writer",
    "clear_complete",
    "is_complete",
    "jsonable",
    "mark_complete",
    "write_json_atomic",
    "write_parquet_atomic",
]

COMPLETE_MARKER = "_COMPLETE"
"""File name of the completion marker written by :func:`mark_complete`."""


def _default_file_mode() -> int:
    # The process umask can only be read by setting it; do it once, at import time.
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_DEFAULT_MODE = _default_file_mode()


def _fsync_dir(directory: Path) -> None:
    """Make a rename durable (POSIX); silently skipped where directories cannot be opened."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some file systems refuse fsync on directories
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_writer(
    path: str | os.PathLike[str], mode: str = "wb", *, encoding: str = "utf-8"
) -> Iterator[IO[Any]]:
    """Open a temporary file that replaces ``path`` atomically when the block succeeds.

    Parameters
    ----------
    path : str or os.PathLike
        The target file. Its directory must exist.
    mode : {"wb", "w"}
        Binary (default) or text mode.
    encoding : str
        Text encoding for ``mode="w"`` (ignored in binary mode).

    Yields
    ------
    file object
        A file open for writing. Do not close it yourself.

    Raises
    ------
    ValueError
        If ``mode`` is not ``"wb"`` or ``"w"``.
    FileNotFoundError
        If the directory of ``path`` does not exist.

    Notes
    -----
    The new file gets the permissions of the file it replaces, or the default permissions
    (``0o666`` minus the umask) if there was none. If the ``with`` block raises, the
    temporary file is deleted, the target is not touched, and the exception propagates.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode: must be one of 'wb', 'w', got {mode!r}")
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise FileNotFoundError(f"{target}: directory {directory} does not exist")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    tmp = Path(tmp_name)
    try:
        try:
            file_mode = os.stat(target).st_mode & 0o7777
        except FileNotFoundError:
            file_mode = _DEFAULT_MODE
        os.chmod(tmp, file_mode)
        if mode == "wb":
            fh: IO[Any] = os.fdopen(fd, "wb")
        else:
            fh = os.fdopen(fd, "w", encoding=encoding, newline="")
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    _fsync_dir(directory)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_writer`).

    Parameters
    ----------
    path : str or os.PathLike
        The target file; its directory must exist.
    data : bytes
        The complete new content.
    """
    with atomic_writer(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_writer`).

    Parameters
    ----------
    path : str or os.PathLike
        The target file; its directory must exist.
    text : str
        The complete new content. Newlines are written as given (no translation).
    encoding : str
        Text encoding.
    """
    with atomic_writer(path, "w", encoding=encoding) as fh:
        fh.write(text)


def write_parquet_atomic(table: Any, path: str | os.PathLike[str], **kwargs: Any) -> None:
    """Write a :class:`pyarrow.Table` to a Parquet file atomically.

    Parameters
    ----------
    table : pyarrow.Table
        The table to write.
    path : str or os.PathLike
        The target file; its directory must exist.
    **kwargs
        Passed on to :func:`pyarrow.parquet.write_table` (e.g. ``compression``).
    """
    import pyarrow.parquet as pq

    with atomic_writer(path, "wb") as fh:
        pq.write_table(table, fh, **kwargs)


def jsonable(obj: Any) -> Any:
    """Convert ``obj`` to plain JSON types, writing non-finite floats as ``None``.

    Parameters
    ----------
    obj : object
        Nested mappings (keys converted with ``str``), lists/tuples, numpy arrays and
        scalars, ``str``, ``bool``, ``int``, ``float``, ``None``, and
        :class:`os.PathLike` (written as strings).

    Returns
    -------
    object
        The same structure built from ``dict``, ``list``, ``str``, ``int``, ``float``,
        ``bool`` and ``None``. ``NaN`` and ``±inf`` become ``None`` (JSON has no token for
        them); numpy arrays become nested lists.

    Raises
    ------
    TypeError
        For any other type, naming it.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"cannot write a {type(obj).__name__} to JSON: {obj!r}")


def write_json_atomic(obj: Any, path: str | os.PathLike[str], *, indent: int = 2) -> None:
    """Write ``obj`` as JSON atomically; non-finite floats are written as ``null``.

    Parameters
    ----------
    obj : object
        Anything :func:`jsonable` accepts.
    path : str or os.PathLike
        The target file; its directory must exist.
    indent : int
        Indentation of the output.

    Notes
    -----
    The output is strict JSON (no ``NaN``/``Infinity`` tokens), UTF-8, with a trailing
    newline. Readers that need NaN back must map ``null`` to NaN where a number is
    expected (as :meth:`servofunnel.sim.results.Result.load` does).
    """
    text = json.dumps(jsonable(obj), indent=indent, allow_nan=False, ensure_ascii=False)
    atomic_write_text(path, text + "\n")


def mark_complete(directory: str | os.PathLike[str]) -> Path:
    """Mark a run directory complete; call it after every other file is written.

    Parameters
    ----------
    directory : str or os.PathLike
        An existing directory.

    Returns
    -------
    pathlib.Path
        The marker file ``directory/_COMPLETE``, a JSON manifest of the regular files in
        the directory (names and sizes in bytes) at the time of marking.

    Raises
    ------
    NotADirectoryError
        If ``directory`` is not a directory.
    """
    d = Path(directory)
    if not d.is_dir():
        raise NotADirectoryError(f"{d}: not a directory")
    files = {
        p.name: p.stat().st_size
        for p in sorted(d.iterdir())
        if p.is_file() and p.name != COMPLETE_MARKER and not p.name.startswith(".")
    }
    marker = d / COMPLETE_MARKER
    write_json_atomic({"files": files}, marker)
    return marker


def clear_complete(directory: str | os.PathLike[str]) -> None:
    """Remove the completion marker (before rewriting the files of a run directory).

    Parameters
    ----------
    directory : str or os.PathLike
        The run directory; nothing happens if it or its marker does not exist.
    """
    marker = Path(directory) / COMPLETE_MARKER
    with contextlib.suppress(FileNotFoundError):
        marker.unlink()
        _fsync_dir(marker.parent)


def is_complete(directory: str | os.PathLike[str]) -> bool:
    """Whether ``directory`` carries a valid completion marker.

    Parameters
    ----------
    directory : str or os.PathLike
        The run directory.

    Returns
    -------
    bool
        True if the marker exists, is a readable manifest, and every file it lists exists
        with the recorded size. False otherwise (including a missing directory).
    """
    d = Path(directory)
    try:
        manifest = json.loads((d / COMPLETE_MARKER).read_text(encoding="utf-8"))
        files = manifest["files"]
        if not isinstance(files, dict):
            return False
        for name, size in files.items():
            if (d / name).stat().st_size != size:
                return False
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return True
