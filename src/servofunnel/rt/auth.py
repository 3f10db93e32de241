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
state copies, two updates and two digests in OpenSSL (0.9-1.3 us on the 2-core development
VM, against 1.75 us for ``hmac.new(...).copy()`` and 2.6 us for the one-shot ``hmac.digest``
in the same run of ``benchmarks/bench_rt.py --auth-only``, which measures it). Tags are
compared with :func:`hmac.compare_digest` (constant time).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
from pathlib import Path

from servofunnel.rt.transport import RTRunError

__all__ = ["NONCE", "TAG", "Auth", "load_key"]

TAG = 16
"""Bytes of the truncated tag."""
NONCE = 16
"""Bytes of each side's nonce."""
_HELLO_DOMAIN = b"SFRT-hello"
_MIN_KEY = 16
_BLOCK = 64  # SHA-256's block size


def _pads(key: bytes):
    """The SHA-256 states after the key's inner and outer pads (RFC 2104)."""
    if len(key) > _BLOCK:
        key = hashlib.sha256(key).digest()
    key = key.ljust(_BLOCK, b"\0")
    inner = hashlib.sha256(bytes(b ^ 0x36 for b in key))
    outer = hashlib.sha256(bytes(b ^ 0x5C for b in key))
    return inner, outer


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

    Attributes
    ----------
    bad_tag : int
        Datagrams dropped because their tag did not verify.
    c_nonce, b_nonce : bytes
        The run's nonces (empty until known).
    """

    def __init__(self, key: bytes):
        self._key = bytes(key)
        self.bad_tag = 0
        self.c_nonce = b""
        self.b_nonce = b""
        self._pending = b""
        self._inner, self._outer = _pads(self._key)
        self._run = None  # the inner state fed with the run's nonces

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
        if self._run is None or m <= 0:
            self.bad_tag += 1
            return -1
        h = self._run_copy()
        h.update(buf[:m])  # a bytearray slice: cheaper than a fresh memoryview of 2 kB
        o = self._outer_copy()
        o.update(h.digest())
        if not hmac.compare_digest(o.digest()[:TAG], buf[m:n]):
            self.bad_tag += 1
            return -1
        return m
