"""Process settings for a real-time run: the best scheduling permitted, and a report of it.

By default (``fifo="auto"``) a run asks for ``SCHED_FIFO`` priority :data:`AUTO_FIFO`
and falls back to the normal scheduler when that is not permitted (no ``CAP_SYS_NICE``,
``RLIMIT_RTPRIO`` 0); either way :attr:`RealtimeSetup.report` says what took effect. Linux
keeps 5 % of each second for other tasks under ``SCHED_FIFO``
(``/proc/sys/kernel/sched_rt_runtime_us``), and the loops only busy-wait a bounded spin
before each deadline, so a real-time run cannot starve the machine.

Helper threads of the run (the log's writer thread) get ``SCHED_FIFO`` priority
:data:`HELPER_FIFO`, below the loop's, when the loop got ``SCHED_FIFO``: the writer shares
the interpreter lock with the loop, and a writer under the normal scheduler can be
preempted by any other process *while it holds the lock*, stalling the loop for a time
slice (seen as held samples clustered just after every chunk hand-over). Above every
normal task, it gives the lock back within the switch interval.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass, field

from servofunnel.rt.transport import RTRunError

__all__ = ["AUTO_FIFO", "HELPER_FIFO", "RealtimeSetup"]

AUTO_FIFO = 50
"""SCHED_FIFO priority asked for by default (``fifo="auto"``)."""
HELPER_FIFO = 1
"""SCHED_FIFO priority of the run's helper threads (below the loop's, above normal tasks)."""
_PR_SET_TIMERSLACK = 29


@dataclass
class RealtimeSetup:
    """Process settings for a real-time run; :meth:`apply` reports what took effect.

    Parameters
    ----------
    cpu : int, optional
        Pin the process to this CPU (``os.sched_setaffinity``).
    fifo : int or "auto" or None
        ``SCHED_FIFO`` priority 1..99; ``"auto"`` (default): priority :data:`AUTO_FIFO`
        where permitted, else the normal scheduler (reported); ``None``: leave the
        scheduler alone.
    timer_slack_ns : int, optional
        ``prctl(PR_SET_TIMERSLACK)`` in ns (Linux; default 1 ns), ``None`` to leave it.
    freeze_gc : bool
        Collect, freeze and disable the garbage collector for the run.

    Attributes
    ----------
    report : list of str
        One line per setting: what was applied, or why not.
    applied_fifo : int or None
        The SCHED_FIFO priority in effect after :meth:`apply`.
    helpers : list of int
        Native ids of the helper threads given ``SCHED_FIFO`` by :meth:`apply`.
    """

    cpu: int | None = None
    fifo: int | str | None = "auto"
    timer_slack_ns: int | None = 1
    freeze_gc: bool = True
    report: list[str] = field(default_factory=list)
    applied_fifo: int | None = None
    helpers: list[int] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        if self.cpu is not None and (int(self.cpu) != self.cpu or self.cpu < 0):
            raise RTRunError(f"--cpu: must be a CPU index >= 0, got {self.cpu!r}")
        if self.fifo is not None and self.fifo != "auto":
            if isinstance(self.fifo, str) or not 1 <= int(self.fifo) <= 99:
                raise RTRunError(
                    f"--fifo: must be a SCHED_FIFO priority in 1..99, 'auto' or 'off', "
                    f"got {self.fifo!r}"
                )
        if self.timer_slack_ns is not None and self.timer_slack_ns < 1:
            raise RTRunError(f"timer slack: must be >= 1 ns, got {self.timer_slack_ns!r}")

    def apply(self, helpers=()) -> list[str]:
        """Apply the settings to the calling thread (and its helper threads).

        Parameters
        ----------
        helpers : iterable of int
            Native thread ids of the run's helper threads (e.g. the log writer's): with
            ``SCHED_FIFO`` for the loop they get priority :data:`HELPER_FIFO`.

        Returns
        -------
        list of str
            :attr:`report`.

        Raises
        ------
        RTRunError
            If ``cpu`` is not one of the CPUs available to the process.
        """
        rep = self.report
        if self.cpu is not None:
            avail = sorted(os.sched_getaffinity(0))
            if self.cpu not in avail:
                raise RTRunError(f"--cpu: CPU {self.cpu} is not available (available: {avail})")
            os.sched_setaffinity(0, {int(self.cpu)})
            rep.append(f"affinity: pinned to CPU {self.cpu}")
        if self.fifo is not None:
            prio = AUTO_FIFO if self.fifo == "auto" else int(self.fifo)
            how = " (default 'auto')" if self.fifo == "auto" else ""
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
                self.applied_fifo = prio
                rep.append(f"scheduler: SCHED_FIFO priority {prio}{how}")
                self._helpers(helpers, min(HELPER_FIFO, prio))
            except OSError as exc:
                rep.append(
                    f"scheduler: SCHED_FIFO {prio}{how} not permitted "
                    f"({exc.strerror or exc}); continuing with SCHED_OTHER"
                )
        else:
            rep.append("scheduler: left as it is (--fifo off)")
        if self.timer_slack_ns is not None:
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
                rc = libc.prctl(
                    _PR_SET_TIMERSLACK, ctypes.c_ulong(int(self.timer_slack_ns)), 0, 0, 0
                )
                rep.append(
                    f"timer slack: {self.timer_slack_ns} ns"
                    if rc == 0
                    else f"timer slack: prctl failed (errno {ctypes.get_errno()})"
                )
            except (OSError, AttributeError) as exc:
                rep.append(f"timer slack: not available ({exc})")
        if self.freeze_gc:
            gc.collect()
            gc.freeze()
            gc.disable()
            rep.append("gc: collected, frozen and disabled for the run")
        return rep

    def _helpers(self, tids, prio: int) -> None:
        done = []
        for tid in tids:
            try:
                os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(prio))
                done.append(int(tid))
            except OSError as exc:
                self.report.append(f"helper thread {tid}: SCHED_FIFO {prio} failed ({exc})")
        if done:
            self.helpers = done
            self.report.append(
                f"helper threads (log writer): SCHED_FIFO priority {prio}, below the loop"
            )

    def restore(self) -> None:
        """Back to the normal scheduler; re-enable the garbage collector."""
        if self.applied_fifo is not None:
            for tid in [0, *self.helpers]:
                try:
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                except OSError:  # a helper that has ended
                    pass
            self.applied_fifo = None
            self.helpers = []
        if self.freeze_gc:
            gc.unfreeze()
            gc.enable()
