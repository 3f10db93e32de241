"""Performance metrics of sampled signals (the paper's metrics).

All functions are pure functions of arrays sampled on a time grid ``t`` (shape ``(N,)``).
Signals are scalar (shape ``(N,)``) or vector valued (shape ``(N, m)``); for vector signals
``||x||`` is the Euclidean norm over the components at each sample.

The paper's metrics use two windows, both *closed* intervals on the sampling grid: the
transient regime ``[0, 10]`` s and the stationary regime ``[10, 15]`` s, so the sample at
``t = 10`` belongs to both. Integrals are the trapezoidal rule over exactly the grid points
inside the window (no interpolation to the window ends).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "PAPER_METRICS",
    "MetricsError",
    "check_time_grid",
    "max_normalised_error",
    "paper_metrics",
    "rms",
    "run_windows",
    "time_outside",
]


class MetricsError(ValueError):
    """Inconsistent input to a metric (shapes, windows, time grid)."""


#: The paper's four metrics, in the order every table and file lists them.
PAPER_METRICS: tuple[str, ...] = ("u_sum_t", "e_sum_t", "sigma2_u_s", "e_sum_s")


def check_time_grid(t: np.ndarray, error: type[Exception] = MetricsError) -> np.ndarray:
    """Return ``t`` as a float array after checking it is a sample grid.

    Parameters
    ----------
    t : array_like
        Sample instants.
    error : type of Exception
        Raised on a bad grid (default :class:`MetricsError`; results raise their own).

    Returns
    -------
    numpy.ndarray, shape (N,)

    Raises
    ------
    error
        If ``t`` is not one-dimensional, not finite, or not strictly increasing.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise error(f"t: must be one-dimensional, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise error("t: must be finite")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise error("t: must be strictly increasing")
    return t


_time_grid = check_time_grid


def _signal(x: np.ndarray, n: int, name: str) -> np.ndarray:
    """Return ``x`` as float array of shape (N, k)."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] != n:
        raise MetricsError(f"{name}: must have shape ({n},) or ({n}, k), got {x.shape}")
    return x


def _window(w: tuple[float, float], name: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in w)
    except (TypeError, ValueError) as exc:
        raise MetricsError(f"{name}: must be a pair (start, end) of numbers, got {w!r}") from exc
    if not (math.isfinite(a) and math.isfinite(b)) or a >= b:
        raise MetricsError(f"{name}: must satisfy start < end (both finite), got ({a}, {b})")
    return a, b


def run_windows(
    duration: float, settle: float | None = None
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Transient and stationary windows of a run of ``duration`` seconds.

    Parameters
    ----------
    duration : float
        Length of the run in s (> 0).
    settle : float, optional
        When the reference settles (e.g. the end ``tf`` of a transition). Used if
        ``0 < settle < duration``; otherwise two thirds of the run.

    Returns
    -------
    ((float, float), (float, float))
        ``[0, t_s]`` and ``[t_s, duration]``. For the paper's runs (transition ending at
        10 s, 15 s long) these are its windows ``[0, 10]`` and ``[10, 15]``.

    Raises
    ------
    MetricsError
        If ``duration`` is not finite and > 0.
    """
    duration = float(duration)
    if not math.isfinite(duration) or duration <= 0:
        raise MetricsError(f"duration: must be finite and > 0 s, got {duration}")
    if settle is not None and math.isfinite(settle) and 0.0 < settle < duration:
        ts = float(settle)
    else:
        ts = 2.0 * duration / 3.0
    return (0.0, ts), (ts, duration)


def _sq_norm(x: np.ndarray) -> np.ndarray:
    return np.sum(x * x, axis=1)


def paper_metrics(
    t: np.ndarray,
    u: np.ndarray,
    e: np.ndarray,
    transient: tuple[float, float] = (0.0, 10.0),
    stationary: tuple[float, float] = (10.0, 15.0),
) -> dict[str, float]:
    """The paper's four metrics of a run.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample instants, strictly increasing.
    u : array_like, shape (N,) or (N, m)
        The input.
    e : array_like, shape (N,) or (N, p)
        The tracking error ``y - y_ref``.
    transient : (float, float)
        Closed transient window ``[start, end]``.
    stationary : (float, float)
        Closed stationary window ``[start, end]``.

    Returns
    -------
    dict
        ``u_sum_t``
            trapezoidal integral of ``||u||^2`` over the samples with
            ``transient[0] <= t <= transient[1]``;
        ``e_sum_t``
            the same for ``||e||^2``;
        ``sigma2_u_s``
            population variance ``(1/N) sum_i (u_i - mean(u))^2`` over the ``N`` samples
            with ``stationary[0] <= t <= stationary[1]``. For ``m > 1`` the sum of the
            per-component variances (the trace of the population covariance, i.e. the mean
            of ``||u_i - mean(u)||^2``);
        ``e_sum_s``
            trapezoidal integral of ``||e||^2`` over the stationary window.

    Raises
    ------
    MetricsError
        If the shapes do not match, ``t`` is not strictly increasing, or a window is not a
        pair ``start < end``.

    Notes
    -----
    A run that ended early (e.g. it left the funnel) is evaluated over the samples it has
    in each window. A window with fewer than 2 samples gives NaN for all its metrics (an
    integral over a single point, or the variance of a single sample, says nothing about
    the window). Non-finite signal values propagate into the metrics as NaN/inf.
    """
    t = _time_grid(t)
    n = t.size
    u2 = _signal(u, n, "u")
    e2 = _signal(e, n, "e")
    t0, t1 = _window(transient, "transient")
    s0, s1 = _window(stationary, "stationary")
    mt = (t >= t0) & (t <= t1)
    ms = (t >= s0) & (t <= s1)
    nan = float("nan")
    out = {"u_sum_t": nan, "e_sum_t": nan, "sigma2_u_s": nan, "e_sum_s": nan}
    with np.errstate(over="ignore", invalid="ignore"):
        _fill(out, t, u2, e2, mt, ms)
    return out


def _fill(
    out: dict[str, float],
    t: np.ndarray,
    u2: np.ndarray,
    e2: np.ndarray,
    mt: np.ndarray,
    ms: np.ndarray,
) -> None:
    if np.count_nonzero(mt) >= 2:
        tt = t[mt]
        out["u_sum_t"] = float(np.trapezoid(_sq_norm(u2[mt]), tt))
        out["e_sum_t"] = float(np.trapezoid(_sq_norm(e2[mt]), tt))
    if np.count_nonzero(ms) >= 2:
        us = u2[ms]
        out["sigma2_u_s"] = float(np.sum(np.var(us, axis=0, ddof=0)))
        out["e_sum_s"] = float(np.trapezoid(_sq_norm(e2[ms]), t[ms]))


def _radius(psi: np.ndarray | float, n: int) -> np.ndarray:
    p = np.asarray(psi, dtype=float)
    if p.ndim == 0:
        p = np.full(n, float(p))
    if p.shape != (n,):
        raise MetricsError(f"psi: must be a scalar or have shape ({n},), got {p.shape}")
    if not np.all(p > 0):
        raise MetricsError("psi: funnel radius must be > 0 at every sample")
    return p


def time_outside(t: np.ndarray, e: np.ndarray, psi: np.ndarray | float) -> float | None:
    """The first sample instant at which the error is on or outside the funnel boundary.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample instants, strictly increasing.
    e : array_like, shape (N,) or (N, p)
        The tracking error.
    psi : float or array_like, shape (N,)
        Funnel radius at each sample (``> 0``).

    Returns
    -------
    float or None
        The first ``t_k`` with ``||e_k|| >= psi_k`` (a non-finite ``||e_k||`` counts as
        outside: a diverged run has left the funnel), or ``None`` if the error stays
        strictly inside at every sample.

    Raises
    ------
    MetricsError
        If the shapes do not match or ``psi`` is not positive.
    """
    t = _time_grid(t)
    norm = np.sqrt(_sq_norm(_signal(e, t.size, "e")))
    p = _radius(psi, t.size)
    outside = ~(norm < p)
    if not outside.any():
        return None
    return float(t[int(np.argmax(outside))])


def max_normalised_error(e: np.ndarray, psi: np.ndarray | float) -> float:
    """Largest ``||e_k|| / psi_k`` over all samples (``< 1`` means inside the funnel).

    Parameters
    ----------
    e : array_like, shape (N,) or (N, p)
        The tracking error, ``N >= 1``.
    psi : float or array_like, shape (N,)
        Funnel radius at each sample (``> 0``).

    Returns
    -------
    float
        ``max_k ||e_k|| / psi_k``; NaN if any error sample is NaN.

    Raises
    ------
    MetricsError
        If ``e`` is empty, the shapes do not match, or ``psi`` is not positive.
    """
    e_arr = np.asarray(e, dtype=float)
    if e_arr.ndim == 0 or e_arr.shape[0] == 0:
        raise MetricsError(f"e: must have at least one sample, got shape {e_arr.shape}")
    n = e_arr.shape[0]
    norm = np.sqrt(_sq_norm(_signal(e_arr, n, "e")))
    return float(np.max(norm / _radius(psi, n)))


def rms(x: np.ndarray, t: np.ndarray | None = None) -> float:
    """Root mean square of a (vector) signal.

    Parameters
    ----------
    x : array_like, shape (N,) or (N, k)
        The signal; for vector signals the squared Euclidean norm is averaged.
    t : array_like, shape (N,), optional
        Sample instants. If given, the time average ``sqrt(trapz(||x||^2, t) / (t[-1] -
        t[0]))`` is returned (needs ``N >= 2``); otherwise the sample average
        ``sqrt(mean_k ||x_k||^2)``.

    Returns
    -------
    float
        The RMS value.

    Raises
    ------
    MetricsError
        If ``x`` is empty, the shapes do not match, or ``t`` has fewer than 2 samples.
    """
    x_arr = np.asarray(x, dtype=float)
    if x_arr.ndim == 0 or x_arr.shape[0] == 0:
        raise MetricsError(f"x: must have at least one sample, got shape {x_arr.shape}")
    n = x_arr.shape[0]
    sq = _sq_norm(_signal(x_arr, n, "x"))
    if t is None:
        return float(np.sqrt(np.mean(sq)))
    tt = _time_grid(t)
    if tt.size != n:
        raise MetricsError(f"t: must have shape ({n},) like x, got {tt.shape}")
    if n < 2:
        raise MetricsError("t: the time-weighted RMS needs at least 2 samples")
    return float(np.sqrt(np.trapezoid(sq, tt) / (tt[-1] - tt[0])))
