"""The loop that runs a compiled sample map over all samples of a run, stopping at an event.

One job: calling the composed ``sf_sample(t_k, X_k, w_k, P) -> (X_{k+1}, log_k)`` of
:class:`~servofunnel.sim.simulator.Simulator` for ``k = 0 .. N-1``: in C (a small loop
compiled into the same library as ``sf_sample``, one ctypes call per run) or, on the CasADi
VM backend, the same loop in Python. Both stop after the first sample whose log sets a
stop flag (error outside the funnel, divergence) or whose next state is not finite, and
both log signal-major (one contiguous row per signal, so a result's signals are views).
"""

from __future__ import annotations

import ctypes
from typing import Any

import numpy as np

from servofunnel.core.kernels import Kernel, KernelLibrary

__all__ = ["SAMPLE_LOOP_C", "bind_sample_loop", "run_sample_loop"]

SAMPLE_LOOP_C = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>
/* Run the generated sf_sample for up to N samples; stop early on an event.
   Returns 0 (all samples), 1 (non-finite state), 2 + j (stop flag j set), -1 (kernel error).
   *k_done is the number of samples logged. LOG is signal-major (nlog rows of N samples),
   so every signal comes out as one contiguous array. Entry j of w_k is W[k * sk + j * sj]
   (sj == 1: sample-major, w_k used in place; else gathered, e.g. signal-major W). */
int sf_run(long long N, const double* t, double* x, long long nx, const double* W,
           long long nw, long long sk, long long sj, const double* P, double* LOG,
           long long nlog, const long long* stop_idx, long long n_stop, long long* k_done) {
    long long sz_arg, sz_res, sz_iw, sz_w, k, j;
    int status = 0;
    sf_sample_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    const double** arg = (const double**)malloc(sizeof(double*) * (sz_arg > 4 ? sz_arg : 4));
    double** res = (double**)malloc(sizeof(double*) * (sz_res > 2 ? sz_res : 2));
    long long* iw = (long long*)malloc(sizeof(long long) * (sz_iw > 1 ? sz_iw : 1));
    double* w = (double*)malloc(sizeof(double) * (sz_w > 1 ? sz_w : 1));
    double* xn = (double*)malloc(sizeof(double) * (nx > 1 ? nx : 1));
    double* lk = (double*)malloc(sizeof(double) * (nlog > 1 ? nlog : 1));
    double* wk = (double*)malloc(sizeof(double) * (nw > 1 ? nw : 1));
    *k_done = 0;
    for (k = 0; k < N; ++k) {
        if (sj == 1) {
            arg[2] = W + k * sk;
        } else {
            for (j = 0; j < nw; ++j) wk[j] = W[k * sk + j * sj];
            arg[2] = wk;
        }
        arg[0] = t + k; arg[1] = x; arg[3] = P;
        res[0] = xn; res[1] = lk;
        if (sf_sample(arg, res, iw, w, 0)) { status = -1; break; }
        for (j = 0; j < nlog; ++j) LOG[j * N + k] = lk[j];
        *k_done = k + 1;
        for (j = 0; j < n_stop; ++j) {
            if (lk[stop_idx[j]] != 0.0) { status = 2 + (int)j; break; }
        }
        if (status) break;
        for (j = 0; j < nx; ++j) {
            if (!isfinite(xn[j])) { status = 1; break; }
        }
        if (status) break;
        memcpy(x, xn, sizeof(double) * nx);
    }
    free(arg); free(res); free(iw); free(w); free(xn); free(lk); free(wk);
    return status;
}
"""
"""C source of ``sf_run``, appended to the generated ``sf_sample`` (``extra_c`` of
:func:`~servofunnel.core.kernels.compile_functions`)."""

_ARGTYPES = [
    ctypes.c_longlong,  # N
    ctypes.c_void_p,  # t
    ctypes.c_void_p,  # x (updated in place)
    ctypes.c_longlong,  # nx
    ctypes.c_void_p,  # W
    ctypes.c_longlong,  # nw
    ctypes.c_longlong,  # sk
    ctypes.c_longlong,  # sj
    ctypes.c_void_p,  # P
    ctypes.c_void_p,  # LOG
    ctypes.c_longlong,  # nlog
    ctypes.c_void_p,  # stop_idx
    ctypes.c_longlong,  # n_stop
    ctypes.c_void_p,  # k_done
]


def bind_sample_loop(lib: KernelLibrary) -> Any:
    """Return the library's ``sf_run`` as a ctypes function, or ``None`` on the VM backend.

    Parameters
    ----------
    lib : KernelLibrary
        A library compiled from ``sf_sample`` with :data:`SAMPLE_LOOP_C` as extra C.

    Returns
    -------
    ctypes function or None
        ``sf_run`` with its argument types set (the argument of :func:`run_sample_loop`).
    """
    if lib.lib is None:
        return None
    fn = lib.symbol("sf_run")
    fn.restype = ctypes.c_int
    fn.argtypes = _ARGTYPES
    return fn


def run_sample_loop(
    fn: Any,
    t_grid: np.ndarray,
    X: np.ndarray,
    W: np.ndarray,
    P: np.ndarray,
    log: np.ndarray,
    stop: np.ndarray,
) -> tuple[int, int]:
    """Run all samples in one call of the compiled loop.

    Parameters
    ----------
    fn : ctypes function or Kernel
        From :func:`bind_sample_loop`; or, on the CasADi VM backend, the ``sf_sample``
        kernel (the same loop in Python, one kernel call per sample).
    t_grid : numpy.ndarray, shape (N,)
        The sample instants (float64, contiguous).
    X : numpy.ndarray, shape (n_x,)
        The composed initial state; overwritten with the state of the last sample run.
    W : numpy.ndarray, shape (N, n_w)
        The exogenous data, row ``k`` = ``w_k``, in any float64 layout whose strides are
        whole entries (sample-major as :meth:`Simulator.exogenous
        <servofunnel.sim.simulator.Simulator.exogenous>` returns it, or signal-major as
        ``run`` stores it); anything else is copied first.
    P : numpy.ndarray, shape (n_p,)
        The parameter vector.
    log : numpy.ndarray, shape (n_log, N)
        Written signal-major, up to the samples run (float64, C-contiguous).
    stop : numpy.ndarray of int64
        Log rows whose non-zero value ends the run.

    Returns
    -------
    (int, int)
        The status code (0 all samples, 1 non-finite state, ``2 + j`` stop flag ``j``)
        and the number of samples logged.

    Raises
    ------
    RuntimeError
        If the generated code reports an error.
    """
    if isinstance(fn, Kernel):
        return _run_kernel_loop(fn, t_grid, X, W, P, log, stop)
    N = len(t_grid)
    if W.dtype != np.float64 or W.ndim != 2 or not W.flags.aligned or any(s % 8 for s in W.strides):
        W = np.ascontiguousarray(W, dtype=float)
    sk, sj = (s // 8 for s in W.strides)
    k_done = ctypes.c_longlong(0)
    code = fn(
        N,
        t_grid.ctypes.data,
        X.ctypes.data,
        X.size,
        W.ctypes.data,
        W.shape[1],
        sk,
        sj,
        P.ctypes.data,
        log.ctypes.data,
        log.shape[0],
        stop.ctypes.data,
        len(stop),
        ctypes.byref(k_done),
    )
    if code < 0:
        raise RuntimeError("compiled sample map returned an error")
    return code, k_done.value


def _run_kernel_loop(kernel, t_grid, X, W, P, log, stop) -> tuple[int, int]:
    """:func:`run_sample_loop` in Python, one kernel call per sample (CasADi VM backend)."""
    N = len(t_grid)
    for k in range(N):
        xn, lg = kernel(t_grid[k], X, W[k], P)
        log[:, k] = lg.reshape(-1)
        for j, i in enumerate(stop):
            if log[i, k] != 0.0:
                return 2 + j, k + 1
        xn = xn.reshape(-1)
        if not np.all(np.isfinite(xn)):
            return 1, k + 1
        X[:] = xn
    return 0, N
