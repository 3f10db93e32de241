"""Optional message authentication of the bench link: HMAC-SHA256 with a pre-shared key.

Specified in ``docs/rt-protocol.md`` (section 14). With a key, every datagram is the
message followed by a 16-byte tag, the first 16 bytes of HMAC-SHA256 with the key over:

* hello: ``b"SFRT-hello" || hello || c_nonce``, and the hello carries ``c_nonce`` (16
  random bytes, fresh per run) between the message and the tag;
* welcome and error: ``c_nonce || message || b_nonce`` (welcome: ``b_nonce``, 16 random
  bytes of the bench, follows the message; error: ``b_nonce`` is empty);
* every later message of the run: ``c_nonce || b_nonce || message``.

The per-run nonce makes datagrams of an earlier run fail their tag (replay across runs);
within a run the sequence rules drop duplicates and late messages (replay within a run). A
datagram whose tag does not verify is dropped and counted, never parsed or applied. Keys
are read from a file that only its owner may read (:func:`load_key`), never from the
command line, and never logged.

**Cost.** HMAC is computed from two SHA-256 states prepared once (the key's inner and outer
pads, RFC 2104; the inner one of the run already fed with both nonces), so a tag costs two
state copies, two updates and two digests. The messages of the run (:meth:`Auth.seal`,
:meth:`Auth.open`) are tagged in ONE C call (:data:`HMAC_C`): the state copies and OpenSSL's
low-level ``SHA256_Update``/``SHA256_Final``, called through function pointers taken from
the libcrypto this interpreter's :mod:`hashlib` already uses, and the tag compared in
constant time in C. The real-time loop's C fast path (:mod:`servofunnel.rt.fastpath`)
calls the same C functions. At the start of each run the C tag of a test message is
checked against :mod:`hashlib`'s; without libcrypto, without a C compiler, or if they
differ, :mod:`hashlib` is used (:attr:`Auth.backend` says which).
``benchmarks/bench_rt.py --auth-only`` measures both. Set-up messages (hello, welcome,
error) always use :mod:`hashlib` and :func:`hmac.compare_digest` (constant time).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import hashlib
import hmac
import os
import stat
from pathlib import Path

from servofunnel.core import capi
from servofunnel.core.kernels import compile_functions
from servofunnel.rt.transport import RTRunError

__all__ = ["BACKENDS", "HMAC_C", "NONCE", "TAG", "Auth", "link_line", "load_key"]

TAG = 16
"""Bytes of the truncated tag."""
NONCE = 16
"""Bytes of each side's nonce."""
_HELLO_DOMAIN = b"SFRT-hello"
_MIN_KEY = 16
_BLOCK = 64  # SHA-256's block size


BACKENDS = ("C (libcrypto SHA256)", "hashlib")
"""Values of :attr:`Auth.backend`: the run's messages tagged in C, or with :mod:`hashlib`."""

_CTX = 256  # bytes reserved per SHA-256 state (OpenSSL's SHA256_CTX has 112)

HMAC_C = """
#include <string.h>
#include <stddef.h>
typedef int (*sf_sha_init_fn)(void*);
typedef int (*sf_sha_update_fn)(void*, const void*, size_t);
typedef int (*sf_sha_final_fn)(unsigned char*, void*);
/* One side of an authenticated run: libcrypto's SHA256_Init/Update/Final, the inner state
   after the key's ipad and the run's nonces, the outer state after the key's opad. */
typedef struct {
  void* init; void* update; void* final;
  unsigned long long run[32];
  unsigned long long outer[32];
} sf_hmac;
/* Start a run: both states from the padded key blocks (64 bytes each) and the nonces. */
int sf_hmac_start(sf_hmac* h, const unsigned char* ipad, const unsigned char* opad,
                  const unsigned char* nonces, long long nn) {
  if (!((sf_sha_init_fn)h->init)(h->run)) return -1;
  if (!((sf_sha_update_fn)h->update)(h->run, ipad, 64)) return -1;
  if (nn > 0 && !((sf_sha_update_fn)h->update)(h->run, nonces, (size_t)nn)) return -1;
  if (!((sf_sha_init_fn)h->init)(h->outer)) return -1;
  if (!((sf_sha_update_fn)h->update)(h->outer, opad, 64)) return -1;
  return 0;
}
/* The 16-byte tag of msg[0:n] (state copies, two updates, two digests). */
void sf_hmac_tag(const sf_hmac* h, const unsigned char* msg, long long n, unsigned char* tag) {
  unsigned long long ctx[32];
  unsigned char d[32];
  memcpy(ctx, h->run, sizeof ctx);
  ((sf_sha_update_fn)h->update)(ctx, msg, (size_t)n);
  ((sf_sha_final_fn)h->final)(d, ctx);
  memcpy(ctx, h->outer, sizeof ctx);
  ((sf_sha_update_fn)h->update)(ctx, d, 32);
  ((sf_sha_final_fn)h->final)(d, ctx);
  memcpy(tag, d, 16);
}
/* Seal in place: the tag of buf[0:m] written to buf[m:m+16]. */
int sf_hmac_seal(const sf_hmac* h, unsigned char* buf, long long m) {
  sf_hmac_tag(h, buf, m, buf + m);
  return 0;
}
/* Open: the message size n - 16 if the tag verifies (compared in constant time), else -1. */
long long sf_hmac_open(const sf_hmac* h, const unsigned char* buf, long long n) {
  unsigned char t[16];
  unsigned int diff = 0;
  long long m = n - 16;
  int i;
  if (m <= 0) return -1;
  sf_hmac_tag(h, buf, m, t);
  for (i = 0; i < 16; ++i) diff |= (unsigned int)(t[i] ^ buf[m + i]);
  return diff ? -1 : m;
}
/* The same as builtin functions (core/capi.py), self the state's address: open(address,
   nbytes) -> int and tag(address, nbytes) -> the 16-byte tag. */
PyObject* sf_hmac_open_py(PyObject* self, PyObject* const* args, long long nargs) {
  long long a[2];
  if (!sf_py_ints(args, nargs, 2, a, "open(address, nbytes)")) return 0;
  return sf_py_fromll(sf_hmac_open((const sf_hmac*)sf_py_asptr(self),
                                   (const unsigned char*)(size_t)a[0], a[1]));
}
PyObject* sf_hmac_tag_py(PyObject* self, PyObject* const* args, long long nargs) {
  long long a[2];
  unsigned char t[16];
  if (!sf_py_ints(args, nargs, 2, a, "tag(address, nbytes)")) return 0;
  sf_hmac_tag((const sf_hmac*)sf_py_asptr(self), (const unsigned char*)(size_t)a[0], a[1], t);
  return sf_py_bytes((const char*)t, 16);
}
"""
"""The C of the run's tags (after :data:`servofunnel.core.capi.PY_C`; compiled once through
:func:`servofunnel.core.kernels.compile_functions`)."""


class HmacState(ctypes.Structure):
    """The C ``sf_hmac`` of one side (:data:`HMAC_C`)."""

    _fields_ = [
        ("init", ctypes.c_void_p),
        ("update", ctypes.c_void_p),
        ("final", ctypes.c_void_p),
        ("run", ctypes.c_ubyte * _CTX),
        ("outer", ctypes.c_ubyte * _CTX),
    ]


def _libcrypto_path() -> str | None:
    """The libcrypto that :mod:`hashlib` links (from this process's maps), else the system's."""
    try:
        import _hashlib  # noqa: F401  (maps libcrypto)

        for line in Path("/proc/self/maps").read_text().splitlines():
            path = line.split()[-1] if line.split() else ""
            if "libcrypto" in path and path.startswith("/"):
                return path
    except (ImportError, OSError):
        pass
    return ctypes.util.find_library("crypto")


_C: dict[str, object] = {}


def c_functions():
    """The compiled :data:`HMAC_C` and libcrypto's SHA-256 entry points, or None.

    Returns
    -------
    tuple or None
        ``(lib, (init, update, final), crypto, builtins)``: the ctypes library, three
        function addresses, libcrypto, whether its builtin-function entries can be used
        (:mod:`servofunnel.core.capi`); None without libcrypto or a C compiler.
    """
    if "c" in _C:
        return _C["c"]
    out = None
    try:
        path = _libcrypto_path()
        crypto = ctypes.CDLL(path) if path else None
        kl = compile_functions([], capi.PY_C + HMAC_C) if crypto is not None else None
        # PyDLL: called with the GIL held (no release and re-acquire per tag, no switch
        # to the log writer thread in between)
        lib = ctypes.PyDLL(str(kl.path)) if kl is not None and kl.lib is not None else None
        if lib is not None:
            vp = ctypes.c_void_p
            ptrs = tuple(
                ctypes.cast(getattr(crypto, f"SHA256_{f}"), vp).value
                for f in ("Init", "Update", "Final")
            )
            lib.sf_hmac_start.restype = ctypes.c_int
            lib.sf_hmac_start.argtypes = [vp, vp, vp, vp, ctypes.c_longlong]
            lib.sf_hmac_tag.restype = None
            lib.sf_hmac_tag.argtypes = [vp, vp, ctypes.c_longlong, vp]
            lib.sf_hmac_open.restype = ctypes.c_longlong
            lib.sf_hmac_open.argtypes = [vp, vp, ctypes.c_longlong]
            out = (lib, ptrs, crypto, capi.init(lib))
    except (OSError, AttributeError):
        out = None
    _C["c"] = out
    return out


def _key_blocks(key: bytes) -> tuple[bytes, bytes]:
    """The key's inner and outer pad blocks (RFC 2104)."""
    if len(key) > _BLOCK:
        key = hashlib.sha256(key).digest()
    key = key.ljust(_BLOCK, b"\0")
    return bytes(b ^ 0x36 for b in key), bytes(b ^ 0x5C for b in key)


def _pads(key: bytes):
    """The SHA-256 states after the key's inner and outer pads (RFC 2104)."""
    ipad, opad = _key_blocks(key)
    return hashlib.sha256(ipad), hashlib.sha256(opad)


def link_line(auth: Auth | None) -> str:
    """The summary's ``link:`` line of a run (controller and bench alike).

    Parameters
    ----------
    auth : Auth or None
        The run's authentication, None if the link is not authenticated.

    Returns
    -------
    str
    """
    if auth is None:
        return "link: not authenticated"
    return f"link: authenticated (HMAC-SHA256, 16-byte tags, per-run nonce; tags: {auth.backend})"


_PINS = 8  # bytearrays whose address is kept (pinned: they cannot be resized meanwhile)


def load_key(path: str | os.PathLike[str], *, name: str = "--key-file") -> bytes:
    """Read a pre-shared key; refuse a file that group or others may read.

    Parameters
    ----------
    path : str or os.PathLike
        The key file: its raw bytes are the key (at least 16 bytes, e.g. from
        ``head -c 32 /dev/urandom > bench.key; chmod 600 bench.key``).
    name : str
        Option name for error messages.

    Returns
    -------
    bytes

    Raises
    ------
    RTRunError
        If the file is missing, too permissive, or shorter than 16 bytes.
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except OSError as exc:
        raise RTRunError(f"{name}: cannot read {p} ({exc.strerror or exc})") from None
    if not stat.S_ISREG(mode):
        raise RTRunError(f"{name}: {p} is not a regular file")
    if mode & 0o077:
        raise RTRunError(
            f"{name}: {p} may be read by group or others (mode {stat.S_IMODE(mode):04o}); "
            f"restrict it: chmod 600 {p}"
        )
    key = p.read_bytes()
    if len(key) < _MIN_KEY:
        raise RTRunError(f"{name}: {p} holds {len(key)} bytes; a key needs at least {_MIN_KEY}")
    return key


class Auth:
    """Seal and open datagrams of one run (one side of the link).

    Parameters
    ----------
    key : bytes
        The pre-shared key (:func:`load_key`).

    use_c : bool, optional
        Tag the run's messages in C when libcrypto and a compiler are available and the
        self-test passes (default True); False: always :mod:`hashlib`.

    Attributes
    ----------
    bad_tag : int
        Datagrams dropped because their tag did not verify.
    c_nonce, b_nonce : bytes
        The run's nonces (empty until known).
    backend : str
        One of :data:`BACKENDS`: how the run's messages are tagged (known once the run
        started).
    """

    def __init__(self, key: bytes, *, use_c: bool = True):
        self._key = bytes(key)
        self.bad_tag = 0
        self.c_nonce = b""
        self.b_nonce = b""
        self._pending = b""
        self._inner, self._outer = _pads(self._key)
        self._run = None  # the inner state fed with the run's nonces
        self._use_c = use_c
        self._c = None  # the C state (HmacState) of the run once it checked out
        self._pins: dict[int, tuple] = {}
        self._hot_seal = self._hot_open = None  # the last bytearrays sealed and opened in C
        self._hot_seal_i = self._hot_open_i = 0
        self._hot_open_n = 0
        self.backend = BACKENDS[1]

    @property
    def ready(self) -> bool:
        """Whether the run's nonces are known (messages of the run can be sealed)."""
        return self._run is not None

    def __repr__(self) -> str:  # never show the key
        return f"Auth(bad_tag={self.bad_tag})"

    def _tag(self, *parts) -> bytes:
        h = self._inner.copy()
        for p in parts:
            h.update(p)
        o = self._outer.copy()
        o.update(h.digest())
        return o.digest()[:TAG]

    def _start_run(self) -> None:
        run = self._inner.copy()
        run.update(self.c_nonce + self.b_nonce)
        self._run = run
        self._run_copy, self._outer_copy = run.copy, self._outer.copy  # bound once: per message
        self._hot_seal = self._hot_open = None  # a new state: nothing bound to the old one
        self._c = None
        self._c = self._start_c() if self._use_c else None
        self.backend = BACKENDS[0] if self._c is not None else BACKENDS[1]

    def _start_c(self) -> HmacState | None:
        """The run's C state, if libcrypto is there and a test tag equals hashlib's."""
        c = c_functions()
        if c is None:
            return None
        lib, (init, update, final), _, builtins = c
        st = HmacState(init, update, final)
        ipad, opad = _key_blocks(self._key)
        nonces = self.c_nonce + self.b_nonce
        if lib.sf_hmac_start(ctypes.addressof(st), ipad, opad, nonces, len(nonces)) != 0:
            return None
        self._tag_buf = ctypes.create_string_buffer(TAG)
        self._tag_at = ctypes.c_void_p(ctypes.addressof(self._tag_buf))
        probe = os.urandom(45)  # self-test: both ways, the same tag
        lib.sf_hmac_tag(ctypes.addressof(st), probe, len(probe), self._tag_at)
        if self._tag_buf.raw != self._seal_py(probe)[len(probe) :]:
            return None
        self._tag_c, self._open_c = lib.sf_hmac_tag, lib.sf_hmac_open
        self._st = ctypes.c_void_p(ctypes.addressof(st))  # a ctypes object: no conversion per call
        self._keep: list = []
        if builtins:  # the per-message calls as builtin functions (no ctypes call)
            self._open_b = capi.builtin(lib, "sf_hmac_open_py", ctypes.addressof(st), self._keep)
            self._tag_b = capi.builtin(lib, "sf_hmac_tag_py", ctypes.addressof(st), self._keep)
        else:  # pragma: no cover - no CPython C API
            self._open_b = functools.partial(self._open_c, self._st)
            self._tag_b = self._tag_ctypes
        return st

    def _tag_ctypes(self, a: int, n: int) -> bytes:
        self._tag_c(self._st, a, n, self._tag_at)
        return self._tag_buf.raw

    @property
    def c_state(self) -> int:
        """Address of the run's C state (``sf_hmac`` of :data:`HMAC_C`), 0 if not in C.

        Returns
        -------
        int
        """
        return ctypes.addressof(self._c) if self._c is not None else 0

    @property
    def c_calls(self) -> tuple[int, int, int] | None:
        """For a caller in C: the run's state and the addresses of ``sf_hmac_open`` and
        ``sf_hmac_tag`` (:data:`HMAC_C`), or None if the run's tags are not made in C.

        Returns
        -------
        tuple of (int, int, int) or None
        """
        if self._c is None:
            return None
        vp = ctypes.c_void_p
        return self.c_state, ctypes.cast(self._open_c, vp).value, ctypes.cast(self._tag_c, vp).value

    def _address(self, buf):
        """A ``void*`` argument for the data of a bytes or bytearray object, else None.

        Bytes are passed as they are; a bytearray's address is kept for the next calls
        (at most 8; pinned: it cannot be resized while kept, e.g. an endpoint's buffer).
        """
        if type(buf) is bytes:
            return buf
        if type(buf) is not bytearray:
            return None
        e = self._pins.get(id(buf))
        if e is not None and e[0] is buf and e[2] == len(buf):
            return e[1]
        if len(self._pins) >= _PINS:
            old = self._pins.pop(next(iter(self._pins)))[0]
            if old is self._hot_seal:
                self._hot_seal = None
            if old is self._hot_open:
                self._hot_open = None
        view = (ctypes.c_char * len(buf)).from_buffer(buf) if len(buf) else None
        if view is None:
            return None
        addr = ctypes.c_void_p(ctypes.addressof(view))
        self._pins[id(buf)] = (buf, addr, len(buf), view)
        return addr

    # controller side ---------------------------------------------------------------
    def seal_hello(self, hello: bytes) -> bytes:
        """The hello with a fresh client nonce (once per run) and its tag.

        Parameters
        ----------
        hello : bytes
            The 40-byte hello.

        Returns
        -------
        bytes
        """
        if not self.c_nonce:
            self.c_nonce = os.urandom(NONCE)
        return hello + self.c_nonce + self._tag(_HELLO_DOMAIN, hello, self.c_nonce)

    def open_reply(self, buf, n: int, with_nonce: bool) -> int:
        """Verify a welcome (``with_nonce``) or an error; start the run on a welcome.

        Parameters
        ----------
        buf : bytes-like
            The received datagram.
        n : int
            Its size.
        with_nonce : bool
            Whether a bench nonce follows the message (a welcome).

        Returns
        -------
        int
            The message's size, or -1 if the tag does not verify (counted).
        """
        extra = TAG + (NONCE if with_nonce else 0)
        m = n - extra
        if m <= 0:
            self.bad_tag += 1
            return -1
        data = bytes(buf[:n])
        msg, nonce, tag = data[:m], data[m : n - TAG], data[n - TAG :]
        if not hmac.compare_digest(tag, self._tag(self.c_nonce, msg, nonce)):
            self.bad_tag += 1
            return -1
        if with_nonce:
            self.b_nonce = nonce
            self._start_run()
        return m

    # bench side ------------------------------------------------------------------------
    def open_hello(self, buf, n: int) -> int:
        """Verify a hello; remember its client nonce (for :meth:`seal_welcome`).

        Parameters
        ----------
        buf : bytes-like
            The received datagram.
        n : int
            Its size.

        Returns
        -------
        int
            The hello's size, or -1 if the tag does not verify (counted).
        """
        m = n - NONCE - TAG
        if m <= 0:
            self.bad_tag += 1
            return -1
        data = bytes(buf[:n])
        msg, nonce, tag = data[:m], data[m : m + NONCE], data[m + NONCE :]
        if not hmac.compare_digest(tag, self._tag(_HELLO_DOMAIN, msg, nonce)):
            self.bad_tag += 1
            return -1
        self._pending = nonce
        return m

    def same_run(self) -> bool:
        """Whether the last verified hello belongs to the run already started (or none is).

        Returns
        -------
        bool
        """
        return not self.b_nonce or self._pending == self.c_nonce

    def seal_welcome(self, welcome: bytes) -> bytes:
        """The welcome for the last verified hello; starts the run (a repeated hello of the
        same run gets the same bench nonce).

        Parameters
        ----------
        welcome : bytes
            The 32-byte welcome.

        Returns
        -------
        bytes
        """
        if self._pending != self.c_nonce or not self.b_nonce:
            self.c_nonce, self.b_nonce = self._pending, os.urandom(NONCE)
            self._start_run()
        return welcome + self.b_nonce + self._tag(self.c_nonce, welcome, self.b_nonce)

    def seal_error(self, error: bytes) -> bytes:
        """An error reply to the last verified hello.

        Parameters
        ----------
        error : bytes
            The 40-byte error.

        Returns
        -------
        bytes
        """
        return error + self._tag(self._pending, error, b"")

    # both sides, during the run --------------------------------------------------------
    def seal(self, msg) -> bytes:
        """A message of the run with its tag.

        Parameters
        ----------
        msg : bytes or bytearray
            The message (e.g. a packer's buffer).

        Returns
        -------
        bytes or bytearray
            ``msg`` followed by its tag (a new object, of the type of ``msg``).
        """
        if msg is self._hot_seal:  # the buffer sealed last time (a packer's): known address
            return msg + self._tag_b(self._hot_seal_i, len(msg))  # (bytes or bytearray)
        if self._c is not None:
            a = self._address(msg)
            if a is not None:
                if type(msg) is bytearray:
                    self._hot_seal, self._hot_seal_i = msg, a.value
                self._tag_c(self._st, a, len(msg), self._tag_at)
                return msg + self._tag_buf.raw
        return self._seal_py(msg)

    def _seal_py(self, msg):
        h = self._run_copy()
        h.update(msg)
        o = self._outer_copy()
        o.update(h.digest())
        return msg + o.digest()[:TAG]  # one allocation (bytes or bytearray, as msg)

    def open(self, buf, n: int) -> int:
        """Verify a message of the run in place.

        Parameters
        ----------
        buf : bytes-like
            The received datagram.
        n : int
            Its size.

        Returns
        -------
        int
            The message's size (its bytes stay at the start of ``buf``), or -1 (counted).
        """
        m = n - TAG
        if buf is self._hot_open and TAG < n <= self._hot_open_n:  # the receive buffer
            if self._open_b(self._hot_open_i, n) < 0:
                self.bad_tag += 1
                return -1
            return m
        if self._run is None or m <= 0 or n > len(buf):
            self.bad_tag += 1
            return -1
        if self._c is not None:
            a = self._address(buf)
            if a is not None:
                if type(buf) is bytearray:
                    self._hot_open, self._hot_open_i, self._hot_open_n = buf, a.value, len(buf)
                if self._open_c(self._st, a, n) < 0:
                    self.bad_tag += 1
                    return -1
                return m
        h = self._run_copy()
        h.update(buf[:m])  # a bytearray slice: cheaper than a fresh memoryview of 2 kB
        o = self._outer_copy()
        o.update(h.digest())
        if not hmac.compare_digest(o.digest()[:TAG], buf[m:n]):
            self.bad_tag += 1
            return -1
        return m
