"""The real-time loop's nominal cycle in one C call (the controller side).

One job: :class:`FastCycle` handles a received measurement entirely in C when it is the
nominal case, and tells the loop to take its Python path otherwise. The C function
(:data:`CYCLE_C`, compiled through :func:`servofunnel.core.kernels.compile_functions`)

1. verifies the datagram's tag (authenticated link: the C functions of
   :mod:`servofunnel.rt.auth`, constant-time compare);
2. parses the measurement (``docs/rt-protocol.md``) and checks that it is **nominal**: the
   next ``seq`` after the last one handled (not the run's last sample), no ``END``,
   ``WATCHDOG`` or ``FAULT`` status bit (``HELD`` is counted), finite ``t`` and ``y``, the
   sample requested (self-clocked), no fault latched, not stopping;
3. copies ``y`` into the controller's input buffer and calls its compiled step
   (:meth:`servofunnel.core.controller.SampledController.c_step`);
4. applies the rules of :meth:`servofunnel.rt.safety.SafetyLayer.step` for that case
   (finite ``u``, the ``outside`` flag, the clip to ``u_max`` with ``CMD_SATURATED``, the
   rate limit ``du_max`` with ``CMD_RATE_LIMITED``, the last good and last sent commands,
   the counters), with the same arithmetic;
5. packs and seals the command into a preallocated buffer and fills the log row and the
   timing arrays (all but the send time: the loop sends, then writes it).

Anything else returns before any state changed (:data:`PYTHON`: the loop's Python path
handles the datagram as if there were no fast path), or, when the controller stepped and
returned non-zero flags (or the ``outside`` flag, or a non-finite ``u``), hands the loop
those flags (:data:`STEPPED`) so that the Python path finishes the step through the
controller's ``_finish`` and raises or handles exactly what ``ctrl.step`` would have. The
counters the C path increments are moved to the safety layer (:meth:`FastCycle.pull`)
before any Python-path cycle and at the end; the Python path's state is given back to C
after it (:meth:`FastCycle.push`). ``tests/rt/test_fastpath.py`` checks, property-based,
that both paths send the same bytes and log the same rows, counters and events.

The loop calls the C function as a Python builtin function (:mod:`servofunnel.core.capi`):
a ctypes call cost 5-6 us from the Python call to the C function's first line in the loop
at 1 kHz, against 1-1.5 us this way. Without the C API it falls back to the ctypes call.
"""

from __future__ import annotations

import ctypes
import functools
import string
import sys
import time
from typing import Any

import numpy as np

from servofunnel.core import capi
from servofunnel.core.kernels import compile_functions
from servofunnel.rt import protocol as P
from servofunnel.rt.auth import TAG

__all__ = ["CYCLE_C", "PYTHON", "STEPPED", "FastCycle", "make_fast_cycle"]

PYTHON = -1
"""Return code: not the nominal case, nothing changed; the Python path handles it."""
STEPPED = -2
"""Return code: the controller stepped and returned flags (:attr:`FastCycle.pending`)."""

CYCLE_C = string.Template(
    """
#include <math.h>
#include <string.h>
#include <limits.h>
#include <time.h>
typedef int (*sf_rt_step_fn)(void*, double);
typedef long long (*sf_rt_open_fn)(const void*, const unsigned char*, long long);
typedef void (*sf_rt_tag_fn)(const void*, const unsigned char*, long long, unsigned char*);
/* Mirrored by FastState (every field 8 bytes). */
typedef struct {
  unsigned char* rx; long long rx_len; unsigned char* tx;
  void* hmac; void* open; void* tag; void* step; void* ctx;
  double* y_in; const double* u_out; const double* outside;
  double* u; double* u_prev; double* u_good; double* y; double* u_bench;
  double dt; double u_max; double lim; long long rate_limit;
  long long m; long long n_last; long long self_clocked;
  double* row_base; long long ncols; const double** src; long long* dst; long long ncopy;
  long long col_y, col_ub, col_u, col_flags, col_status, col_start, col_recv, col_cend;
  long long* ta_seq; long long* ta_start; long long* ta_recv; long long* ta_cend;
  long long ta_n; long long t0;
  long long enabled, last_seq, want, start;
  long long handled, saturated, rate_limited, cycles, bench_held;
  long long p_seq, p_status, p_flags; double p_tb;
} sf_rt_fast;

static long long sf_rt_now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (long long)ts.tv_sec * 1000000000LL + (long long)ts.tv_nsec;
}

long long sf_rt_sizeof(void) { return (long long)sizeof(sf_rt_fast); }

long long sf_rt_cycle(sf_rt_fast* s, long long nb, long long recv, long long row_i,
                      long long ta_i) {
  const unsigned char* b = s->rx;
  const long long m = s->m;
  long long n = nb, i, k, seq, start, cend;
  unsigned long long useq;
  unsigned int status, flags = 0, zero = 0;
  unsigned short mm;
  double tb, v, t;
  int f, bad = 0, over = 0, fast = 0;
  if (!s->enabled || nb < 0 || nb > s->rx_len) return -1;
  if (s->hmac) {
    n = ((sf_rt_open_fn)s->open)(s->hmac, b, nb);
    if (n < 0) return -1;
  }
  if (n != 32 + 16 * m) return -1;
  if (memcmp(b, "SFRT", 4) != 0 || b[4] != $VERSION || b[5] != $KIND_MEAS) return -1;
  memcpy(&mm, b + 6, 2);
  if ((long long)mm != m) return -1;
  memcpy(&useq, b + 8, 8);
  memcpy(&status, b + 16, 4);
  if (useq > (unsigned long long)LLONG_MAX) return -1;
  seq = (long long)useq;
  if (seq != s->last_seq + 1 || seq >= s->n_last) return -1;
  if (s->want >= 0 && seq != s->want) return -1;
  if (status & $MEAS_BITS) return -1;  /* END, WATCHDOG, FAULT: the Python path ends */
  memcpy(&tb, b + 24, 8);
  if (!isfinite(tb)) return -1;
  for (i = 0; i < m; ++i) {
    memcpy(&v, b + 32 + 8 * i, 8);
    if (!isfinite(v)) return -1;
  }
  /* the nominal case: from here on the state changes */
  for (i = 0; i < m; ++i) {
    memcpy(&v, b + 32 + 8 * i, 8);
    s->y[i] = v;
    s->y_in[i] = v;
    memcpy(&v, b + 32 + 8 * (m + i), 8);
    s->u_bench[i] = v;
  }
  t = (double)seq * s->dt;
  f = ((sf_rt_step_fn)s->step)(s->ctx, t);
  for (i = 0; i < m; ++i) if (!isfinite(s->u_out[i])) bad = 1;
  if (f != 0 || bad || (s->outside && s->outside[0] != 0.0)) {
    s->p_seq = seq; s->p_status = status; s->p_flags = f; s->p_tb = tb;
    return -2;
  }
  double* u = s->u;
  const double* up = s->u_prev;
  for (i = 0; i < m; ++i) u[i] = s->u_out[i];
  for (i = 0; i < m; ++i) if (fabs(u[i]) > s->u_max) over = 1;
  if (over) {
    for (i = 0; i < m; ++i) {
      if (u[i] > s->u_max) u[i] = s->u_max;
      else if (u[i] < -s->u_max) u[i] = -s->u_max;
    }
    flags |= $CMD_SATURATED;
    s->saturated++;
  }
  if (s->rate_limit) {
    const double lim = s->lim;
    for (i = 0; i < m; ++i) if (fabs(u[i] - up[i]) > lim) fast = 1;
    if (fast) {
      for (i = 0; i < m; ++i) {
        double du = u[i] - up[i];
        if (du > lim) du = lim;
        else if (du < -lim) du = -lim;
        u[i] = up[i] + du;
      }
      flags |= $CMD_RATE_LIMITED;
      s->rate_limited++;
    }
  }
  for (i = 0; i < m; ++i) {
    s->u_good[i] = u[i];
    s->u_prev[i] = u[i];
  }
  s->handled++;
  s->cycles++;
  if (status & $MEAS_HELD) s->bench_held++; /* the bench held its last input: counted */
  s->last_seq = seq;
  /* the command, sealed */
  unsigned char* o = s->tx;
  memcpy(o, "SFRT", 4);
  o[4] = $VERSION;
  o[5] = $KIND_CMD;
  memcpy(o + 6, &mm, 2);
  memcpy(o + 8, &useq, 8);
  memcpy(o + 16, &flags, 4);
  memcpy(o + 20, &zero, 4);
  memcpy(o + 24, u, 8 * m);
  if (s->hmac) ((sf_rt_tag_fn)s->tag)(s->hmac, o, 24 + 8 * m, o + 24 + 8 * m);
  cend = sf_rt_now();
  /* the log row and the timing arrays (the send time is the loop's) */
  double* row = s->row_base + row_i * s->ncols;
  row[0] = (double)seq * s->dt;
  row[1] = (double)seq;
  row[2] = tb;
  for (i = 0; i < m; ++i) {
    row[s->col_y + i] = s->y[i];
    row[s->col_ub + i] = s->u_bench[i];
    row[s->col_u + i] = u[i];
  }
  for (k = 0; k < s->ncopy; ++k) row[s->dst[k]] = *s->src[k];
  row[s->col_flags] = (double)flags;
  row[s->col_status] = (double)status;
  start = (s->self_clocked ? s->start : recv) - s->t0;
  row[s->col_start] = (double)start;
  row[s->col_recv] = (double)(recv - s->t0);
  row[s->col_cend] = (double)(cend - s->t0);
  if (ta_i >= 0 && ta_i < s->ta_n) {
    s->ta_seq[ta_i] = seq;
    s->ta_start[ta_i] = start;
    s->ta_recv[ta_i] = recv - s->t0;
    s->ta_cend[ta_i] = cend - s->t0;
  }
  return seq;
}

/* The same as a Python builtin function (core/capi.py): cycle(nb, recv, row, ti) -> int,
   its state the address held by the function's self. */
PyObject* sf_rt_cycle_py(PyObject* self, PyObject* const* args, long long nargs) {
  long long a[4];
  if (!sf_py_ints(args, nargs, 4, a, "cycle(nbytes, t_recv_ns, log_row, timing_index)"))
    return 0;
  return sf_py_fromll(sf_rt_cycle((sf_rt_fast*)sf_py_asptr(self), a[0], a[1], a[2], a[3]));
}
"""
)
"""The C of the nominal cycle (``$``-fields: the protocol's constants)."""

_P = ctypes.c_void_p
_L = ctypes.c_longlong
_D = ctypes.c_double


class FastState(ctypes.Structure):
    """The C ``sf_rt_fast`` (:data:`CYCLE_C`): buffers, limits, and the state shared with
    the safety layer."""

    _fields_ = [
        ("rx", _P),
        ("rx_len", _L),
        *((f, _P) for f in ("tx", "hmac", "open", "tag", "step", "ctx")),
        *((f, _P) for f in ("y_in", "u_out", "outside", "u", "u_prev", "u_good", "y", "u_bench")),
        ("dt", _D),
        ("u_max", _D),
        ("lim", _D),
        *((f, _L) for f in ("rate_limit", "m", "n_last", "self_clocked")),
        ("row_base", _P),
        ("ncols", _L),
        ("src", _P),
        ("dst", _P),
        ("ncopy", _L),
        *(
            (f, _L)
            for f in (
                "col_y",
                "col_ub",
                "col_u",
                "col_flags",
                "col_status",
                "col_start",
                "col_recv",
                "col_cend",
            )
        ),
        *((f, _P) for f in ("ta_seq", "ta_start", "ta_recv", "ta_cend")),
        *((f, _L) for f in ("ta_n", "t0", "enabled", "last_seq", "want", "start")),
        *((f, _L) for f in ("handled", "saturated", "rate_limited", "cycles", "bench_held")),
        *((f, _L) for f in ("p_seq", "p_status", "p_flags")),
        ("p_tb", _D),
    ]


def _source() -> str:
    return capi.PY_C + CYCLE_C.substitute(
        VERSION=P.VERSION,
        KIND_MEAS=P.KIND_MEASUREMENT,
        KIND_CMD=P.KIND_COMMAND,
        MEAS_BITS=P.MEAS_END | P.MEAS_WATCHDOG | P.MEAS_FAULT,
        MEAS_HELD=P.MEAS_HELD,
        CMD_SATURATED=P.CMD_SATURATED,
        CMD_RATE_LIMITED=P.CMD_RATE_LIMITED,
    )


@functools.cache
def _library():
    """The compiled cycle (called with the GIL held), or None without a C compiler; built
    and bound once per process."""
    kl = compile_functions([], _source())
    if kl.lib is None:
        return None
    lib = ctypes.PyDLL(str(kl.path))  # no GIL release per cycle (no switch to the writer)
    lib.sf_rt_sizeof.restype = _L
    if lib.sf_rt_sizeof() != ctypes.sizeof(FastState):  # pragma: no cover - a layout bug
        raise RuntimeError("rt.fastpath: FastState does not match sf_rt_fast")
    fn = lib.sf_rt_cycle
    fn.restype = _L
    fn.argtypes = [_P, _L, _L, _L, _L]
    builtin = lib if capi.init(lib) else None
    return fn, builtin


def _address(buf: bytearray):
    """A pinned ctypes view of a bytearray (the buffer cannot be resized while it lives)."""
    return (ctypes.c_char * len(buf)).from_buffer(buf)


def _f64(a: Any) -> bool:
    return isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous


class FastCycle:
    """The C cycle bound to one run of the loop (built by :func:`make_fast_cycle`).

    Parameters
    ----------
    run : servofunnel.rt.loop._Run
        The loop's run: its endpoint, controller, safety layer, log, timing arrays,
        columns, buffers ``y`` and ``u_bench``, authentication and options.
    cycle : tuple
        ``sf_rt_cycle`` of :data:`CYCLE_C` as a ctypes function, and the library to take
        its builtin-function entry ``sf_rt_cycle_py`` from (None: called through ctypes).
    step : tuple of (int, int, int, int)
        The controller's compiled step (``c_step()``).

    Attributes
    ----------
    state : FastState
        The C state.
    tx : bytearray
        The command datagram the C cycle fills (with room for its tag).
    call : callable
        ``call(nbytes, t_recv_ns, log_row, timing_index)``: the seq handled (>= 0),
        :data:`PYTHON` or :data:`STEPPED` (a builtin function; TypeError on bad
        arguments).
    """

    def __init__(self, run: Any, cycle, step: tuple[int, int, int, int]):
        self.run = run
        ctrl, safety, m = run.ctrl, run.safety, run.m
        s = self.state = FastState()
        self._keep: list[Any] = []
        rx = _address(run.ep.buf)
        self.tx = bytearray(P.command_size(m) + (TAG if run.auth is not None else 0))
        tx = _address(self.tx)
        self._keep += [rx, tx]
        s.rx, s.rx_len, s.tx = ctypes.addressof(rx), len(run.ep.buf), ctypes.addressof(tx)
        s.step, s.ctx, y_in, u_out = step
        s.y_in, s.u_out = y_in, u_out
        out = ctrl.last.get("outside")
        s.outside = out.ctypes.data if out is not None else None
        for name, a in (
            ("u", safety.u),
            ("u_prev", safety.u_prev),
            ("u_good", safety.u_good),
            ("y", run.y),
            ("u_bench", run.u_bench),
        ):
            setattr(s, name, a.ctypes.data)
        opts = safety.opts
        s.dt, s.u_max = safety.dt, opts.u_max
        s.lim = opts.du_max * safety.dt * 1  # as SafetyLayer.step with no skipped sample
        s.rate_limit = int(opts.du_max < float("inf"))
        s.m, s.n_last, s.self_clocked = m, run.n - 1, int(bool(run.opts.self_clocked))
        c = run.cols
        src, dst = [], []
        for v, sl in run._views:
            for j in range(v.size):
                src.append(v.ctypes.data + j * v.strides[0])
                dst.append(sl.start + j)
        self._src = np.array(src or [0], dtype=np.uintp)
        self._dst = np.array(dst or [0], dtype=np.int64)
        s.src, s.dst, s.ncopy = self._src.ctypes.data, self._dst.ctypes.data, len(src)
        s.ncols = run.log.buf.shape[1]
        s.col_y, s.col_ub, s.col_u = c["y"].start, c["u_bench"].start, c["u"].start
        s.col_flags, s.col_status = c["flags"], c["bench_status"]
        s.col_start, s.col_recv = c["rt.start_ns"], c["rt.recv_ns"]
        s.col_cend = c["rt.compute_end_ns"]
        self.col_send = c["rt.send_ns"]
        ta = run.timing
        s.ta_seq, s.ta_start = ta.seq.ctypes.data, ta.start.ctypes.data
        s.ta_recv, s.ta_cend = ta.recv.ctypes.data, ta.compute_end.ctypes.data
        s.ta_n = ta.n
        s.want = -1
        s.last_seq = -1
        fn, builtin = cycle
        if builtin is not None:
            self.call = capi.builtin(builtin, "sf_rt_cycle_py", ctypes.addressof(s), self._keep)
        else:  # no CPython C API: through ctypes
            self.call = functools.partial(fn, _P(ctypes.addressof(s)))
        self.push()

    @property
    def cycles(self) -> int:
        """Measurements handled in C so far.

        Returns
        -------
        int
        """
        return int(self.state.cycles)

    @property
    def pending(self) -> tuple[int, float, int, int]:
        """After :data:`STEPPED`: ``(seq, t_bench, status, flags)`` of that measurement.

        Returns
        -------
        tuple of (int, float, int, int)
        """
        s = self.state
        return int(s.p_seq), float(s.p_tb), int(s.p_status), int(s.p_flags)

    def pull(self) -> None:
        """Move the C path's counts into the safety layer (before a Python-path cycle)."""
        s = self.state
        if s.bench_held:
            self.run.counts["bench_held"] += s.bench_held
            s.bench_held = 0
        if s.handled:
            c = self.run.safety.counts
            c["handled"] += s.handled
            c["saturated"] += s.saturated
            c["rate_limited"] += s.rate_limited
            s.handled = s.saturated = s.rate_limited = 0
            self.run.safety.computed = self.run.safety.accepted = True

    def push(self) -> None:
        """Give the Python path's state to C (after a Python-path cycle): whether the next
        measurement may be nominal, the last seq, the log's current array, the key."""
        run, s = self.run, self.state
        safety, auth = run.safety, run.auth
        s.last_seq = safety.last_seq
        s.t0 = run.t0
        s.row_base = run.log.buf.ctypes.data
        calls = auth.c_calls if auth is not None else None
        if calls is not None:
            s.hmac, s.open, s.tag = calls
        s.enabled = int(
            safety.fault is None
            and not safety.stop
            and safety.counts["handled"] > 0
            and not run.ctrl._first
            and (auth is None or calls is not None)
            and run.end is None
        )

    def rebase(self) -> None:
        """The log moved on to another array (a chunk was handed to the writer)."""
        self.state.row_base = self.run.log.buf.ctypes.data

    def request(self, k: int, start: int) -> None:
        """Self-clocked: sample ``k`` was requested at ``start`` (ns).

        Parameters
        ----------
        k : int
            The sample requested.
        start : int
            The cycle's start (``perf_counter_ns``).
        """
        s = self.state
        s.want, s.start = k, start


def make_fast_cycle(run: Any) -> tuple[FastCycle | None, str]:
    """The C cycle for ``run`` if it applies, with the path's description for the summary.

    Parameters
    ----------
    run : servofunnel.rt.loop._Run
        The loop's run (see :class:`FastCycle`).

    Returns
    -------
    tuple of (FastCycle or None, str)
        The fast cycle (None: the Python path only) and ``"C fast path"`` or
        ``"Python (<why>)"``.
    """
    if not getattr(run.opts, "fast_path", True):
        return None, "Python (fast path off)"
    c_step = getattr(run.ctrl, "c_step", None)
    step = c_step() if c_step is not None else None
    if step is None or not hasattr(run.ctrl, "_finish"):
        return None, "Python (the controller has no compiled step)"
    if sys.byteorder != "little":  # pragma: no cover - the protocol is little-endian
        return None, "Python (big-endian host)"
    if time.get_clock_info("perf_counter").implementation != "clock_gettime(CLOCK_MONOTONIC)":
        return None, "Python (perf_counter is not CLOCK_MONOTONIC)"  # pragma: no cover
    arrays = [run.safety.u, run.safety.u_prev, run.safety.u_good, run.y, run.u_bench]
    if not all(_f64(a) for a in arrays) or not all(_f64(v) for v, _ in run._views):
        return None, "Python (buffers not float64)"  # pragma: no cover
    out = run.ctrl.last.get("outside")
    if out is not None and not _f64(out):
        return None, "Python (buffers not float64)"  # pragma: no cover
    if run.auth is not None and getattr(run.auth, "_use_c", False) is False:
        return None, "Python (authentication in hashlib)"
    cycle = _library()
    if cycle is None:  # pragma: no cover - the controller's step compiled, so this does
        return None, "Python (no C compiler)"
    return FastCycle(run, cycle, step), "C fast path"
