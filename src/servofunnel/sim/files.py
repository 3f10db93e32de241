"""Atomic file writing and run-directory completion markers.

Every file servofunnel writes (time series, run summaries, resolved configs) goes through
:func:`atomic_writer`: the data is written to a temporary file in the *same directory* as
the target, flushed and ``fsync``-ed, and then moved over the target with
:func:`os.replace` (atomic on POSIX and Windows for paths on one file system). A reader
therefore sees either the old file or the complete new one, never a partial file; if
writing fails, the temporary file is removed and any old file is left untouched.

A run directory holds several files. :func:`mark_complete` writes a ``_COMPLETE`` marker
*last*; it lists the files of the run with their sizes and SHA-256 digests.
:func:`is_complete` (and :func:`check_complete`, which says why not) checks the marker,
the sizes and the digests, so a directory that was being written when the process died,
whose files were rewritten after marking, or whose bytes were altered never looks complete.

A process killed inside :func:`atomic_writer` leaves its hidden temporary file
(``.NAME.PID.XXXX.tmp``). The next atomic write into the same directory, and
:func:`remove_stale_temporaries` (which ``servofunnel show`` calls), remove those of
processes that no longer run.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "COMPLETE_MARKER",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_writer",
    "check_complete",
    "clear_complete",
    "file_sha256",
    "is_complete",
    "jsonable",
    "manifest_files",
    "mark_complete",
    "remove_stale_temporaries",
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
    remove_stale_temporaries(directory)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp", dir=directory
    )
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


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_temporaries(directory: str | os.PathLike[str]) -> list[str]:
    """Remove the temporary files that killed atomic writers left in ``directory``.

    Parameters
    ----------
    directory : str or os.PathLike
        The directory (nothing happens if it does not exist or cannot be listed).

    Returns
    -------
    list of str
        Names removed: hidden ``.NAME.PID.XXXX.tmp`` files of :func:`atomic_writer` whose
        process ``PID`` no longer runs. Those of live processes (a concurrent writer) are
        kept.
    """
    removed = []
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for entry in entries:
        name = entry.name
        if not (name.startswith(".") and name.endswith(".tmp")):
            continue
        parts = name[:-4].split(".")
        if len(parts) < 4 or not parts[-2].isdigit():  # not one of ours
            continue
        if _pid_alive(int(parts[-2])):
            continue
        with contextlib.suppress(OSError):
            os.unlink(entry.path)
            removed.append(name)
    return removed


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


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 digest of a file's bytes, as 64 hex digits.

    Parameters
    ----------
    path : str or os.PathLike
        A regular file.
    """
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def mark_complete(
    directory: str | os.PathLike[str], files: Iterable[str] | None = None
) -> Path:
    """Mark a run directory complete; call it after every other file is written.

    Parameters
    ----------
    directory : str or os.PathLike
        An existing directory.
    files : iterable of str, optional
        Names (relative to ``directory``) of the files this run wrote; only these are
        listed. Default: every regular, non-hidden file in the directory.

    Returns
    -------
    pathlib.Path
        The marker file ``directory/_COMPLETE``: a JSON manifest
        ``{"files": {name: {"size": bytes, "sha256": hex}}}``.

    Raises
    ------
    NotADirectoryError
        If ``directory`` is not a directory.
    FileNotFoundError
        If a listed file does not exist.
    """
    d = Path(directory)
    if not d.is_dir():
        raise NotADirectoryError(f"{d}: not a directory")
    if files is None:
        names = [
            p.name
            for p in sorted(d.iterdir())
            if p.is_file() and p.name != COMPLETE_MARKER and not p.name.startswith(".")
        ]
    else:
        names = sorted(set(files) - {COMPLETE_MARKER})
    manifest = {}
    for name in names:
        f = d / name
        if not f.is_file():
            raise FileNotFoundError(f"{f}: listed for the completion marker but not a file")
        manifest[name] = {"size": f.stat().st_size, "sha256": file_sha256(f)}
    marker = d / COMPLETE_MARKER
    write_json_atomic({"files": manifest}, marker)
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


def manifest_files(directory: str | os.PathLike[str]) -> list[str]:
    """The file names a directory's completion marker lists (empty if none is readable).

    Parameters
    ----------
    directory : str or os.PathLike
        A run directory.
    """
    try:
        files = json.loads((Path(directory) / COMPLETE_MARKER).read_text(encoding="utf-8"))
        files = files["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    return [str(k) for k in files] if isinstance(files, dict) else []


def check_complete(directory: str | os.PathLike[str]) -> str | None:
    """Why ``directory`` is not a complete run directory, or ``None`` if it is.

    Parameters
    ----------
    directory : str or os.PathLike
        The run directory.

    Returns
    -------
    str or None
        ``None`` if the marker exists, is a manifest of the current format, and every
        file it lists exists with the recorded size and SHA-256 digest; else one line
        saying what is wrong (missing marker, unreadable manifest, a file missing, of
        another size or with other content).
    """
    d = Path(directory)
    marker = d / COMPLETE_MARKER
    try:
        text = marker.read_text(encoding="utf-8")
    except FileNotFoundError:
        return f"no completion marker {COMPLETE_MARKER} (the run did not finish writing)"
    except (OSError, UnicodeDecodeError) as exc:
        return f"completion marker unreadable ({exc.__class__.__name__})"
    try:
        files = json.loads(text)["files"]
        if not isinstance(files, dict):
            raise TypeError
        entries = [(str(n), int(e["size"]), str(e["sha256"])) for n, e in files.items()]
    except (ValueError, KeyError, TypeError):
        return "completion marker is not a manifest of sizes and SHA-256 digests"
    for name, size, digest in entries:
        f = d / name
        try:
            actual = f.stat().st_size
            if not f.is_file():
                return f"{name}: listed in the marker but not a regular file"
            if actual != size:
                return f"{name}: {actual} bytes, the marker says {size}"
            if file_sha256(f) != digest:
                return f"{name}: content differs from its SHA-256 digest in the marker"
        except FileNotFoundError:
            return f"{name}: listed in the marker but missing"
        except OSError as exc:
            return f"{name}: unreadable ({exc.strerror or exc.__class__.__name__})"
    return None


def is_complete(directory: str | os.PathLike[str]) -> bool:
    """Whether ``directory`` carries a valid completion marker (see :func:`check_complete`).

    Parameters
    ----------
    directory : str or os.PathLike
        The run directory.

    Returns
    -------
    bool
        True if every file the marker lists has the recorded size and SHA-256 digest.
        False otherwise (including a missing directory).
    """
    return check_complete(directory) is None
