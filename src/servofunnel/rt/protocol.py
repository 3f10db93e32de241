"""The UDP message format between a bench and the controller (version 1).

Every message is one UDP datagram, little-endian, fixed layout, 8-byte aligned payload.
All messages start with the same 24-byte header:

=======  ====  =========  ====================================================
offset   size  type       field
=======  ====  =========  ====================================================
0        4     char[4]    magic ``b"SFRT"``
4        1     uint8      protocol version (:data:`VERSION` = 1)
5        1     uint8      kind: 1 measurement, 2 command, 3 hello, 4 request
6        2     uint16     m: number of outputs / inputs in the payload
8        8     uint64     seq: sample index ``k`` (``t_k = k * dt``)
16       4     uint32     status bits (measurement) or flag bits (command, hello)
20       4     uint32     reserved, send 0, ignore on receipt
=======  ====  =========  ====================================================

Payloads (after the header, at offset 24):

* **measurement** (bench -> controller): ``float64 t`` (the bench's sample instant in s)
  then ``float64 y[m]``; total ``32 + 8 m`` bytes.
* **command** (controller -> bench): ``float64 u[m]``; total ``24 + 8 m`` bytes. ``seq``
  is the ``seq`` of the measurement it answers.
* **hello** (controller -> bench, ``seq = 0``): ``float64 rate`` (Hz, the controller's
  expected sampling rate); total 32 bytes. Starts a run; repeated until the first
  measurement arrives.
* **request** (controller -> bench, self-clocked mode only, no payload): 24 bytes; asks a
  polled bench for the measurement with sample index ``seq``.

The full specification, with the rules for stale, duplicated and malformed packets, is in
``docs/rt-protocol.md``. Everything here packs into and unpacks from preallocated buffers
(``struct.pack_into`` / ``unpack_from``); a malformed datagram raises nothing: the
``parse_*`` functions return ``None`` and the caller counts it.
"""

from __future__ import annotations

import math
import struct

__all__ = [
    "CMD_HOLD",
    "CMD_RATE_LIMITED",
    "CMD_SATURATED",
    "CMD_STOP",
    "CMD_ZERO",
    "HEADER",
    "KIND_COMMAND",
    "KIND_HELLO",
    "KIND_MEASUREMENT",
    "KIND_REQUEST",
    "MAGIC",
    "MEAS_END",
    "MEAS_FAULT",
    "MEAS_HELD",
    "MEAS_WATCHDOG",
    "VERSION",
    "CommandPacker",
    "MeasurementPacker",
    "ProtocolError",
    "command_size",
    "measurement_size",
    "pack_hello",
    "pack_request",
    "parse_command",
    "parse_header",
    "parse_hello",
    "parse_measurement",
]

MAGIC = b"SFRT"
"""First four bytes of every message."""
VERSION = 1
"""Protocol version written and accepted."""

KIND_MEASUREMENT = 1
KIND_COMMAND = 2
KIND_HELLO = 3
KIND_REQUEST = 4

# measurement status bits (bench -> controller)
MEAS_WATCHDOG = 1 << 0
"""The bench's watchdog has tripped: the input is held at zero."""
MEAS_HELD = 1 << 1
"""The command for the previous sample did not arrive in time; the bench held the last one."""
MEAS_END = 1 << 2
"""The bench ends the run after this measurement (no reply expected)."""
MEAS_FAULT = 1 << 3
"""A bench-side fault (e.g. the plant state became non-finite); the input is zero."""

# command flag bits (controller -> bench)
CMD_HOLD = 1 << 0
"""The controller's safety policy holds the last good command."""
CMD_ZERO = 1 << 1
"""The controller's safety policy sends zero."""
CMD_STOP = 1 << 2
"""Final command: the controller stops; the bench sets the input to zero and ends the run."""
CMD_SATURATED = 1 << 3
"""At least one entry of ``u`` was clipped to the input limit."""
CMD_RATE_LIMITED = 1 << 4
"""At least one entry of ``u`` was limited by the rate limit."""

HEADER = struct.Struct("<4sBBHQII")
"""The common 24-byte header: magic, version, kind, m, seq, status/flags, reserved."""
_F64 = struct.Struct("<d")
_HEADER_SIZE = HEADER.size
_MAX_M = 256


class ProtocolError(ValueError):
    """A parameter of the protocol (``m``, a buffer size) is out of range."""


def _check_m(m: int) -> int:
    if isinstance(m, bool) or int(m) != m or not 1 <= m <= _MAX_M:
        raise ProtocolError(f"m: must be an integer in [1, {_MAX_M}], got {m!r}")
    return int(m)


def measurement_size(m: int) -> int:
    """Size in bytes of a measurement with ``m`` outputs (``32 + 8 m``).

    Parameters
    ----------
    m : int
        Number of outputs, 1 to 256.

    Returns
    -------
    int
    """
    return _HEADER_SIZE + 8 + 8 * _check_m(m)


def command_size(m: int) -> int:
    """Size in bytes of a command with ``m`` inputs (``24 + 8 m``).

    Parameters
    ----------
    m : int
        Number of inputs, 1 to 256.

    Returns
    -------
    int
    """
    return _HEADER_SIZE + 8 * _check_m(m)


class MeasurementPacker:
    """A preallocated measurement datagram, filled in place (no allocation per packet).

    Parameters
    ----------
    m : int
        Number of outputs, 1 to 256.

    Attributes
    ----------
    buffer : bytearray
        The datagram (``32 + 8 m`` bytes); send it after :meth:`pack`.
    """

    def __init__(self, m: int):
        self.m = _check_m(m)
        self.buffer = bytearray(measurement_size(self.m))
        self._body = struct.Struct(f"<d{self.m}d")

    def pack(self, seq: int, t: float, y, status: int = 0) -> bytearray:
        """Write a measurement into :attr:`buffer` and return it.

        Parameters
        ----------
        seq : int
            Sample index ``k >= 0``.
        t : float
            The bench's sample instant in s.
        y : sequence of float
            The ``m`` measured outputs (may be non-finite; the controller decides).
        status : int
            Status bits (``MEAS_*``).

        Returns
        -------
        bytearray
            :attr:`buffer`.
        """
        HEADER.pack_into(self.buffer, 0, MAGIC, VERSION, KIND_MEASUREMENT, self.m, seq, status, 0)
        self._body.pack_into(self.buffer, _HEADER_SIZE, t, *y)
        return self.buffer


class CommandPacker:
    """A preallocated command datagram, filled in place.

    Parameters
    ----------
    m : int
        Number of inputs, 1 to 256.

    Attributes
    ----------
    buffer : bytearray
        The datagram (``24 + 8 m`` bytes).
    """

    def __init__(self, m: int):
        self.m = _check_m(m)
        self.buffer = bytearray(command_size(self.m))
        self._body = struct.Struct(f"<{self.m}d")

    def pack(self, seq: int, u, flags: int = 0) -> bytearray:
        """Write a command into :attr:`buffer` and return it.

        Parameters
        ----------
        seq : int
            The ``seq`` of the measurement this command answers.
        u : sequence of float
            The ``m`` inputs.
        flags : int
            Flag bits (``CMD_*``).

        Returns
        -------
        bytearray
            :attr:`buffer`.
        """
        HEADER.pack_into(self.buffer, 0, MAGIC, VERSION, KIND_COMMAND, self.m, seq, flags, 0)
        self._body.pack_into(self.buffer, _HEADER_SIZE, *u)
        return self.buffer


def pack_hello(m: int, rate: float) -> bytes:
    """The hello datagram that starts a run.

    Parameters
    ----------
    m : int
        Number of inputs/outputs the controller expects.
    rate : float
        The controller's sampling rate in Hz (> 0).

    Returns
    -------
    bytes
        32 bytes.
    """
    if not (math.isfinite(rate) and rate > 0):
        raise ProtocolError(f"rate: must be a finite number > 0 Hz, got {rate!r}")
    return HEADER.pack(MAGIC, VERSION, KIND_HELLO, _check_m(m), 0, 0, 0) + _F64.pack(rate)


def pack_request(buffer: bytearray, m: int, seq: int) -> bytearray:
    """Fill a 24-byte request datagram (self-clocked mode) in place.

    Parameters
    ----------
    buffer : bytearray
        At least 24 bytes.
    m : int
        Number of outputs expected in the reply.
    seq : int
        Sample index requested.

    Returns
    -------
    bytearray
        ``buffer``.
    """
    HEADER.pack_into(buffer, 0, MAGIC, VERSION, KIND_REQUEST, m, seq, 0, 0)
    return buffer


def parse_header(data, n: int) -> tuple[int, int, int, int] | None:
    """Check magic and version of a received datagram.

    Parameters
    ----------
    data : bytes-like
        The receive buffer.
    n : int
        Number of valid bytes in ``data``.

    Returns
    -------
    tuple of (kind, m, seq, bits) or None
        ``None`` if the datagram is shorter than the header or has the wrong magic or
        version.
    """
    if n < _HEADER_SIZE:
        return None
    magic, version, kind, m, seq, bits, _ = HEADER.unpack_from(data, 0)
    if magic != MAGIC or version != VERSION:
        return None
    return kind, m, seq, bits


def parse_measurement(data, n: int, m: int, y_out) -> tuple[int, float, int] | None:
    """Parse a measurement with exactly ``m`` outputs into ``y_out``.

    Parameters
    ----------
    data : bytes-like
        The receive buffer.
    n : int
        Number of valid bytes.
    m : int
        Expected number of outputs.
    y_out : numpy.ndarray
        Float array of length ``m``, overwritten with ``y`` on success.

    Returns
    -------
    tuple of (seq, t, status) or None
        ``None`` for a malformed datagram (wrong magic, version, kind, ``m`` or length).
    """
    h = parse_header(data, n)
    if h is None or h[0] != KIND_MEASUREMENT or h[1] != m or n != _HEADER_SIZE + 8 + 8 * m:
        return None
    (t,) = _F64.unpack_from(data, _HEADER_SIZE)
    for i in range(m):
        y_out[i] = _F64.unpack_from(data, _HEADER_SIZE + 8 + 8 * i)[0]
    return h[2], t, h[3]


def parse_command(data, n: int, m: int, u_out) -> tuple[int, int] | None:
    """Parse a command with exactly ``m`` inputs into ``u_out``.

    Parameters
    ----------
    data : bytes-like
        The receive buffer.
    n : int
        Number of valid bytes.
    m : int
        Expected number of inputs.
    u_out : numpy.ndarray
        Float array of length ``m``, overwritten with ``u`` on success.

    Returns
    -------
    tuple of (seq, flags) or None
        ``None`` for a malformed datagram (wrong magic, version, kind, ``m`` or length).
    """
    h = parse_header(data, n)
    if h is None or h[0] != KIND_COMMAND or h[1] != m or n != _HEADER_SIZE + 8 * m:
        return None
    for i in range(m):
        u_out[i] = _F64.unpack_from(data, _HEADER_SIZE + 8 * i)[0]
    return h[2], h[3]


def parse_hello(data, n: int) -> tuple[int, float] | None:
    """Parse a hello datagram.

    Parameters
    ----------
    data : bytes-like
        The receive buffer.
    n : int
        Number of valid bytes.

    Returns
    -------
    tuple of (m, rate) or None
        ``None`` if malformed.
    """
    h = parse_header(data, n)
    if h is None or h[0] != KIND_HELLO or n != _HEADER_SIZE + 8 or not 1 <= h[1] <= _MAX_M:
        return None
    (rate,) = _F64.unpack_from(data, _HEADER_SIZE)
    return h[1], rate
