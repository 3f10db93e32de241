"""The one table of run statuses: what each means, whether the run completed, its exit code.

Every runner (the simulator, the real-time loop, the simulated bench) ends a run with one
of these statuses, and every command maps it to its exit code here. A status other than
``"ok"`` always comes with at least one event naming the time and the values.

========================  ==========  ====  =============================================
status                    completed   exit  meaning
========================  ==========  ====  =============================================
``ok``                    yes         0     every sample run; the error stayed in the funnel
``left_funnel``           see below   1     the error left the funnel (``||e|| >= psi``)
``newton_failed``         no          1     a feedforward Newton step did not converge
``nonfinite``             no          1     a non-finite measurement, input or state
``diverged``              no          1     the simulated state grew beyond every bound
``fault``                 no          1     a fault policy ended the run (real time)
``bench_timeout``         no          1     the bench stopped answering (real time)
``bench_fault``           no          1     the bench reported a fault or a tripped watchdog
``ended_early``           no          1     the bench ended the run before its last sample
``watchdog``              no          1     the bench's watchdog zeroed the input
``seq_jump``              no          1     a measurement's seq jumped beyond the window
``bench_refused``         no          1     the bench refused the hello (version, m, rate)
``controller_stop``       yes         0     the controller ended the run normally (bench side)
``interrupted``           no          130   Ctrl-C or SIGTERM
``running``               no          -     a run directory whose run has not ended
========================  ==========  ====  =============================================

``left_funnel`` is "completed" when the runner was told to carry on after an exit
(``stop_on_exit = false``): all samples are then present, but the status still says that
the funnel was left, and each exit and re-entry is an event.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["STATUSES", "Status", "exit_code", "is_success", "message"]


@dataclass(frozen=True)
class Status:
    """One run status.

    Attributes
    ----------
    name : str
        The status string stored in results and ``run.json``.
    success : bool
        Whether a command that produced it exits 0.
    exit : int
        The exit code of a command whose run ended so.
    message : str
        One line for the user.
    """

    name: str
    success: bool
    exit: int
    message: str


STATUSES: dict[str, Status] = {
    s.name: s
    for s in (
        Status("ok", True, 0, "every sample run, the error stayed inside the funnel"),
        Status("left_funnel", False, 1, "the tracking error left the funnel"),
        Status("newton_failed", False, 1, "a feedforward Newton step did not converge"),
        Status("nonfinite", False, 1, "a non-finite measurement, input or state"),
        Status("diverged", False, 1, "the simulated state grew beyond every bound"),
        Status("fault", False, 1, "a fault policy ended the run"),
        Status("bench_timeout", False, 1, "the bench stopped answering"),
        Status("bench_fault", False, 1, "the bench reported a fault or a tripped watchdog"),
        Status("ended_early", False, 1, "the bench ended the run before its last sample"),
        Status("watchdog", False, 1, "the bench's watchdog zeroed the input"),
        Status("seq_jump", False, 1, "a measurement's seq jumped beyond the accepted window"),
        Status("bench_refused", False, 1, "the bench refused the hello (version, m or rate)"),
        Status("controller_stop", True, 0, "the controller ended the run normally"),
        Status("interrupted", False, 130, "interrupted (Ctrl-C or SIGTERM)"),
        Status("running", False, 1, "the run has not ended (or its process died)"),
    )
}


def _get(status: str) -> Status:
    try:
        return STATUSES[status]
    except KeyError:
        raise ValueError(f"unknown run status {status!r}; known: {', '.join(STATUSES)}") from None


def exit_code(status: str) -> int:
    """The exit code of a command whose run ended with ``status``.

    Parameters
    ----------
    status : str
        A run status, one of the keys of :data:`STATUSES`.

    Returns
    -------
    int
        0, 1 or 130, as in the table above.

    Raises
    ------
    ValueError
        If ``status`` is not a known status.
    """
    return _get(status).exit


def is_success(status: str) -> bool:
    """Whether ``status`` is a normal end.

    Parameters
    ----------
    status : str
        A run status, one of the keys of :data:`STATUSES`.

    Returns
    -------
    bool
        True for ``ok`` and ``controller_stop``.

    Raises
    ------
    ValueError
        If ``status`` is not a known status.
    """
    return _get(status).success


def message(status: str) -> str:
    """One line describing ``status``.

    Parameters
    ----------
    status : str
        A run status, one of the keys of :data:`STATUSES`.

    Returns
    -------
    str
        The status's one-line message for the user.

    Raises
    ------
    ValueError
        If ``status`` is not a known status.
    """
    return _get(status).message
