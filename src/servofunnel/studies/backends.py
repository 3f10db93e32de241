"""Where a study's batches run: this process, a local process pool, or a Dask cluster.

Every backend has the same contract (:class:`Backend`): ``slots`` is how many batches it
computes at once (the cluster's worker threads, not this machine's cores), and
:meth:`Backend.run` computes batches and hands each finished one to a callback in the
client process, in completion order. At most ``window`` batches are in flight; the
others are submitted as batches finish, so payloads are built lazily and a lost worker
only costs the batches it had not finished.

* Local pool workers die with their parent: each sets ``PR_SET_PDEATHSIG`` (Linux, via
  ``prctl``) or, elsewhere, watches its parent's pid from a thread.
* On Dask, each future is released as soon as its result is in the client (the client
  writes it to disk before asking for more), so a worker lost late recomputes only what
  it had not yet delivered.
* A scheduler that cannot be reached or is lost mid-study, and a batch that keeps killing
  its workers, are reported as one line (:class:`ClusterError`); finished batches are kept.
"""

from __future__ import annotations

import os
import re
import signal
import sys
import threading
import uuid
from collections.abc import Callable, Iterable
from typing import Any

from servofunnel.errors import UserError

__all__ = [
    "DASK_CONNECT_TIMEOUT",
    "Backend",
    "ClusterError",
    "DaskBackend",
    "LocalBackend",
    "check_scheduler_address",
    "die_with_parent",
    "open_backend",
]

DASK_CONNECT_TIMEOUT = "10s"
"""How long ``--scheduler`` waits for the scheduler to answer (also the time the client
tries to reconnect to a lost scheduler before giving up)."""

OnResult = Callable[[int, Any], None]

_ADDRESS = re.compile(
    r"^(?:(?P<proto>tcp|tls|ws|wss)://)?(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+)"
    r":(?P<port>[0-9]+)$"
)


class ClusterError(RuntimeError):
    """The cluster failed (scheduler lost, workers killed): one line for the user."""


def check_scheduler_address(address: str) -> str:
    """Check a Dask scheduler address before connecting.

    Parameters
    ----------
    address : str
        ``tcp://HOST:PORT`` (also ``tls://``, ``ws://``, ``wss://``, or ``HOST:PORT``).

    Returns
    -------
    str
        The address with its protocol (``tcp://`` if none was given).

    Raises
    ------
    UserError
        One line naming ``scheduler`` and the accepted form.
    """
    m = _ADDRESS.match(address.strip()) if isinstance(address, str) else None
    if m is None:
        raise UserError(f"scheduler: expected tcp://HOST:PORT, got {address!r}")
    port = int(m["port"])
    if not 1 <= port <= 65535:
        raise UserError(f"scheduler: port must be in [1, 65535], got {port} in {address!r}")
    return f"{m['proto'] or 'tcp'}://{m['host']}:{port}"


def die_with_parent(parent_pid: int) -> None:
    """Make this process end when ``parent_pid`` (its parent) ends.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, then a check that the parent did not
    already die before the call. Elsewhere (or if ``prctl`` fails): a daemon thread that
    checks the parent's pid twice a second.

    Parameters
    ----------
    parent_pid : int
        The expected parent.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) == 0:  # 1 = PR_SET_PDEATHSIG
                if os.getppid() != parent_pid:
                    os._exit(1)
                return
        except (OSError, AttributeError):  # pragma: no cover - no libc / no prctl
            pass

    def watch() -> None:  # pragma: no cover - exercised on non-Linux systems only
        import time

        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="servofunnel-parent-watch", daemon=True).start()


def _init_pool_worker(parent_pid: int) -> None:
    die_with_parent(parent_pid)
    # Ctrl-C goes to the whole process group; the client handles it and keeps every
    # finished part, workers just stop with the pool.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class Backend:
    """Computes batches; see the module docstring.

    Attributes
    ----------
    slots : int
        Batches computed at the same time.
    """

    slots: int = 1

    def window(self) -> int:
        """Batches in flight at most (submitted, not yet handed to the callback)."""
        return 2 * self.slots + 2

    def run(self, payloads: Iterable[Any], on_result: OnResult, fn: Callable) -> None:
        """Compute ``fn(payload)`` for every payload; ``on_result(index, result)`` each.

        Parameters
        ----------
        payloads : iterable
            The batches (consumed lazily).
        on_result : callable
            Called in this process as batches finish; an exception from it stops the
            study and propagates unchanged.
        fn : callable
            The function shipped to workers (picklable).
        """
        for i, p in enumerate(payloads):
            on_result(i, fn(p))

    def close(self) -> None:
        """Release the backend's resources."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LocalBackend(Backend):
    """This process (``workers <= 1``) or a pool of forked worker processes.

    Parameters
    ----------
    workers : int, optional
        Worker processes (default: all cores; 0 or 1 computes in this process).
    """

    def __init__(self, workers: int | None = None) -> None:
        n = (os.cpu_count() or 1) if workers is None else int(workers)
        if n < 0:
            raise UserError(f"workers: must be >= 0, got {n}")
        self.slots = max(1, n)

    def run(self, payloads: Iterable[Any], on_result: OnResult, fn: Callable) -> None:
        """Compute ``fn(payload)`` for every payload, in worker processes when ``slots > 1``.

        Parameters
        ----------
        payloads : iterable
            The batches (all read up front).
        on_result : callable
            ``on_result(index, result)``, called in this process as batches finish (in
            completion order); an exception from it stops the study and propagates.
        fn : callable
            The function run on each payload (picklable).

        Raises
        ------
        ClusterError
            If a worker process dies; the batches delivered so far are kept.
        """
        items = list(payloads) if not isinstance(payloads, list) else payloads
        if self.slots <= 1 or len(items) <= 1:
            super().run(items, on_result, fn)
            return
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from concurrent.futures.process import BrokenProcessPool

        ctx = mp.get_context("fork") if sys.platform.startswith("linux") else mp.get_context()
        ex = ProcessPoolExecutor(max_workers=min(self.slots, len(items)), mp_context=ctx,
                                 initializer=_init_pool_worker, initargs=(os.getpid(),))
        try:
            it = iter(enumerate(items))
            pending: dict[Any, int] = {}

            def submit() -> None:
                nxt = next(it, None)
                if nxt is not None:
                    pending[ex.submit(fn, nxt[1])] = nxt[0]

            delivered = 0
            for _ in range(self.window()):
                submit()
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    on_result(i, fut.result())
                    delivered += 1
                    submit()
        except BrokenProcessPool:
            ex.shutdown(wait=False, cancel_futures=True)
            raise ClusterError(
                f"local worker pool: a worker process died (killed or crashed) after "
                f"{delivered} finished batches; finished batches are kept, run again to "
                "resume") from None
        except BaseException:
            ex.shutdown(wait=False, cancel_futures=True)
            raise
        ex.shutdown(wait=True)


class DaskBackend(Backend):
    """The workers of a running Dask scheduler.

    Parameters
    ----------
    address : str
        The scheduler (checked by :func:`check_scheduler_address`).
    timeout : str, optional
        Connection timeout (default :data:`DASK_CONNECT_TIMEOUT`).

    Raises
    ------
    UserError
        If the address is malformed, the scheduler cannot be reached or
        dask.distributed is not installed.
    """

    def __init__(self, address: str, timeout: str | None = None) -> None:
        self.address = check_scheduler_address(address)
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - dask is an optional dependency
            raise UserError(
                "scheduler: needs dask.distributed (pip install 'dask[distributed]')"
            ) from None
        t = timeout or DASK_CONNECT_TIMEOUT
        self._quiet = _silence_distributed()
        try:
            self.client = Client(self.address, timeout=t)
        except (OSError, TimeoutError, ValueError) as exc:
            _restore(self._quiet)
            raise UserError(f"scheduler {self.address}: cannot connect ({exc})") from None
        try:
            threads = sum(self.client.nthreads().values())
        except Exception:  # a scheduler lost right after connecting
            threads = 0
        # No worker yet (they may join later): plan for two, as a small cluster.
        self.slots = max(1, threads) if threads else 2

    def run(self, payloads: Iterable[Any], on_result: OnResult, fn: Callable) -> None:
        """Compute ``fn(payload)`` for every payload on the Dask cluster.

        Parameters
        ----------
        payloads : iterable
            The batches (consumed lazily, a window of them in flight).
        on_result : callable
            ``on_result(index, result)``, called in this process as batches finish (in
            completion order); an exception from it stops the study and propagates.
        fn : callable
            The function shipped to the workers (picklable); a batch is retried twice.

        Raises
        ------
        ClusterError
            If the scheduler is lost or a batch keeps killing its workers.
        """
        from distributed import as_completed

        prefix = f"servofunnel-batch-{uuid.uuid4().hex[:8]}"
        it = iter(enumerate(payloads))
        index: dict[str, int] = {}
        ac = as_completed()
        delivered = 0

        def submit() -> None:
            nxt = next(it, None)
            if nxt is not None:
                f = self.client.submit(fn, nxt[1], pure=False, retries=2,
                                       key=f"{prefix}-{nxt[0]}")
                index[f.key] = nxt[0]
                ac.add(f)

        def guarded(step: Callable[[], Any]) -> Any:
            try:
                return step()
            except StopIteration:
                raise
            except Exception as exc:
                raise ClusterError(self._lost(exc, delivered)) from exc

        def take() -> tuple[int, Any]:
            fut = next(ac)
            i = index.pop(fut.key)
            result = fut.result()
            fut.release()  # the result is here: the cluster may forget it
            return i, result

        try:
            for _ in range(self.window()):
                guarded(submit)
            while True:
                try:
                    i, result = guarded(take)
                except StopIteration:
                    break
                on_result(i, result)  # its exceptions propagate unchanged
                delivered += 1
                guarded(submit)
        finally:
            try:
                self.client.cancel(list(ac.futures))
            except Exception:  # the scheduler may be gone
                pass

    def _lost(self, exc: BaseException, delivered: int) -> str:
        name = type(exc).__name__
        text = str(exc).splitlines()[0][:200] if str(exc) else ""
        if name == "KilledWorker":
            what = f"a batch killed its workers repeatedly ({text})"
        elif isinstance(exc, (OSError, TimeoutError)) or "Cancelled" in name or "Comm" in name:
            what = f"lost the scheduler ({name}{': ' + text if text else ''})"
        else:
            what = f"a batch failed on the cluster ({name}: {text})"
        return (f"scheduler {self.address}: {what} after {delivered} finished batches; "
                "finished batches are kept, run again to resume")

    def close(self) -> None:
        """Disconnect from the scheduler (quietly if it is gone)."""
        try:
            self.client.close(timeout=2)
        except Exception:  # closing a client whose scheduler died
            pass
        finally:
            _restore(self._quiet)


def _silence_distributed() -> dict[str, int]:
    """Mute dask.distributed's own log records in this process (a lost scheduler logs
    40 lines of tracebacks); :class:`ClusterError` carries the cause in one line."""
    import logging

    names = ["distributed", *(n for n in logging.root.manager.loggerDict
                              if n.startswith("distributed."))]
    old = {}
    for n in names:
        lg = logging.getLogger(n)
        old[n] = lg.level
        lg.setLevel(logging.CRITICAL + 1)
    return old


def _restore(levels: dict[str, int]) -> None:
    import logging

    for n, level in levels.items():
        logging.getLogger(n).setLevel(level)


def open_backend(workers: int | None = None, scheduler: str | None = None) -> Backend:
    """The backend for ``workers`` local processes or a Dask ``scheduler``.

    Parameters
    ----------
    workers : int, optional
        Local worker processes (default all cores; ignored with ``scheduler``).
    scheduler : str, optional
        A Dask scheduler address.

    Returns
    -------
    Backend
        Use it as a context manager (it closes the Dask client).
    """
    if scheduler:
        return DaskBackend(scheduler)
    return LocalBackend(workers)
