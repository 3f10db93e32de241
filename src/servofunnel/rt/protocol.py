"""The UDP message format between a bench and the controller (protocol version 2).

The specification is ``docs/rt-protocol.md``; this module is its byte layout and nothing
else. Every message is one UDP datagram, little-endian, fixed layout. All messages start
with the same 24-byte header:

=======  ====  =========  ====================================================
offset   size  type       field
=======  ====  =========  ====================================================
0        4     char[4]    magic ``b"SFRT"``
4        1     uint8      protocol version (:data:`VERSION` = 2)
5        1     uint8      kind (:data:`KIND_MEASUREMENT` ... :data:`KIND_ERROR`)
6        2     uint16     m: number of outputs / inputs
8        8     uint64     seq
16       4     uint32     status bits, flag bits or error code
20       4     uint32     reserved, send 0, ignore on receipt
=======  ====  =========  ====================================================

Payloads after the header (offset 24):

* **measurement** (bench -> controller, ``32 + 16 m`` bytes): ``float64 t``,
  ``float64 y[m]``, ``float64 u_applied[m]`` (the input the bench held over
  ``[t_{k-1}, t_k)``);
* **command** (controller -> bench, ``24 + 8 m``): ``float64 u[m]``;
* **hello** (controller -> bench, 40): ``float64 rate``, ``uint16 vmin``, ``uint16 vmax``,
  ``uint32 reserved``;
* **request** (controller -> polled bench, 24): no payload;
* **welcome** (bench -> controller, 32): ``float64 rate`` (the bench's);
* **error** (bench -> controller, 40): ``float64 rate`` (the bench's), ``uint16 vmin``,
  ``uint16 vmax``, ``uint32 reserved``; the error code in the bits field.

Everything packs into and unpacks from preallocated buffers (``struct.pack_into`` /
``unpack_from``); a malformed datagram raises nothing: the ``parse_*`` functions return
``None`` and the caller counts it.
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
    "ERROR_NAMES",
    "ERR_AUTH",
    "ERR_BUSY",
    "ERR_M",
    "ERR_RATE",
    "ERR_VERSION",
    "HEADER",
    "KIND_COMMAND",
    "KIND_ERROR",
    "KIND_HELLO",
    "KIND_MEASUREMENT",
    "KIND_REQUEST",
    "KIND_WELCOME",
    "MAGIC",
    "MEAS_END",
    "MEAS_FAULT",
    "MEAS_HELD",
    "MEAS_WATCHDOG",
    "VERSION",
    "VERSION_MAX",
    "VERSION_MIN",
    "CommandPacker",
    "MeasurementPacker",
    "ProtocolError",
    "command_size",
    "hello_size",
    "measurement_size",
    "negotiate",
    "pack_error",
    "pack_hello",
    "pack_request",
    "pack_welcome",
    "parse_command",
    "parse_error",
    "parse_header",
    "parse_hello",
    "parse_measurement",
    "parse_welcome",
]

MAGIC = b"SFRT"
"""First four bytes of every message."""
VERSION = 2
"""Protocol version written by this implementation."""
VERSION_MIN = 2
"""Lowest protocol version this implementation speaks (offered in the hello)."""
VERSION_MAX = 2
"""Highest protocol version this implementation speaks."""

KIND_MEASUREMENT = 1
KIND_COMMAND = 2
KIND_HELLO = 3
KIND_REQUEST = 4
KIND_WELCOME = 5
KIND_ERROR = 6

# measurement status bits (bench -> controller)
MEAS_WATCHDOG = 1 << 0
"""The bench's watchdog has tripped: the input is zero (latched)."""
MEAS_HELD = 1 << 1
"""No command for the previous sample was applied in time; the bench held the last one."""
MEAS_END = 1 << 2
"""The bench ends the run with this message (no reply expected)."""
MEAS_FAULT = 1 << 3
"""A bench-side fault (e.g. the plant state became non-finite); the input is zero."""

# command flag bits (controller -> bench)
CMD_HOLD = 1 << 0
"""The controller's safety policy holds the last good command."""
CMD_ZERO = 1 << 1
"""The controller's safety policy sends zero."""
CMD_STOP = 1 << 2
"""Final command: the bench sets the input to zero and ends the run."""
CMD_SATURATED = 1 << 3
"""At least one entry of ``u`` was clipped to the input limit."""
CMD_RATE_LIMITED = 1 << 4
"""At least one entry of ``u`` was limited by the rate limit."""

# error codes (bits field of an error message)
ERR_VERSION = 1
"""No protocol version in common (the error carries the bench's range)."""
ERR_M = 2
"""The hello's ``m`` differs from the bench's number of inputs/outputs."""
ERR_RATE = 3
"""The hello's rate differs from the bench's (the error carries the bench's rate)."""
ERR_BUSY = 4
"""Another controller drives the bench."""
ERR_AUTH = 5
"""The bench authenticates its link and the hello carries no tag (sent without a tag)."""
ERROR_NAMES = {
    ERR_VERSION: "version",
    ERR_M: "m",
    ERR_RATE: "rate",
    ERR_BUSY: "busy",
    ERR_AUTH: "auth",
}
"""Error code -> short name."""

HEADER = struct.Struct("<4sBBHQII")
"""The common 24-byte header: magic, version, kind, m, seq, bits, reserved."""
_F64 = struct.Struct("<d")
_HELLO = struct.Struct("<dHHI")
_HEADER_SIZE = HEADER.size
_MAX_M = 256
_HELLO_SIZE = _HEADER_SIZE + _HELLO.size
_WELCOME_SIZE = _HEADER_SIZE + 8


class ProtocolError(ValueError):
    """A parameter of the protocol (``m``, a rate, a version) is out of range."""


def _check_m(m: int) -> int:
    if isinstance(m, bool) or int(m) != m or not 1 <= m <= _MAX_M:
        raise ProtocolError(f"m: must be an integer in [1, {_MAX_M}], got {m!r}")
    return int(m)


def _check_rate(rate: float) -> float:
    if not (math.isfinite(rate) and rate > 0):
        raise ProtocolError(f"rate: must be a finite number > 0 Hz, got {rate!r}")
    return float(rate)


def measurement_size(m: int) -> int:
    """Size in bytes of a measurement with ``m`` outputs (``32 + 16 m``).

    Parameters
    ----------
    m : int
        Number of outputs, 1 to 256.

    Returns
    -------
    int
    """
    return _HEADER_SIZE + 8 + 16 * _check_m(m)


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


def hello_size() -> int:
    """Size in bytes of a hello and of an error message (40).

    Returns
    -------
    int
    """
    return _HELLO_SIZE


class MeasurementPacker:
    """A preallocated measurement datagram, filled in place (no allocation per packet).

    Parameters
    ----------
    m : int
        Number of outputs, 1 to 256.
    version : int
        Protocol version to write (the negotiated one).

    Attributes
    ----------
    buffer : bytearray
        The datagram (``32 + 16 m`` bytes); send it after :meth:`pack`.
    """

    def __init__(self, m: int, version: int = VERSION):
        self.m = _check_m(m)
        self.version = int(version)
        self.buffer = bytearray(measurement_size(self.m))
        self._body = struct.Struct(f"<d{2 * self.m}d")

    def pack(self, seq: int, t: float, y, u_applied, status: int = 0) -> bytearray:
        """Write a measurement into :attr:`buffer` and return it.

        Parameters
        ----------
        seq : int
            Sample index ``k >= 0`` (for END: the number of samples run).
        t : float
            The bench's sample instant in s.
        y : sequence of float
            The ``m`` measured outputs (may be non-finite; the controller decides).
        u_applied : sequence of float
            The ``m`` inputs the bench held over ``[t_{k-1}, t_k)``.
        status : int
            Status bits (``MEAS_*``).

        Returns
        -------
        bytearray
            :attr:`buffer`.
        """
        HEADER.pack_into(
            self.buffer, 0, MAGIC, self.version, KIND_MEASUREMENT, self.m, seq, status, 0
        )
        self._body.pack_into(self.buffer, _HEADER_SIZE, t, *y, *u_applied)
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
        self._scalar = self.m == 1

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
        if self._scalar:
            _F64.pack_into(self.buffer, _HEADER_SIZE, u[0])
        else:
            self._body.pack_into(self.buffer, _HEADER_SIZE, *u)
        return self.buffer


def pack_hello(m: int, rate: float, vmin: int = VERSION_MIN, vmax: int = VERSION_MAX) -> bytes:
    """The hello datagram that starts a run (offers versions ``vmin..vmax``).

    Parameters
    ----------
    m : int
        Number of inputs/outputs the controller expects.
    rate : float
        The controller's sampling rate in Hz (> 0).
    vmin, vmax : int
        The range of protocol versions offered (``1 <= vmin <= vmax <= 255``).

    Returns
    -------
    bytes
        40 bytes.
    """
    if not 1 <= vmin <= vmax <= 255:
        raise ProtocolError(f"versions: need 1 <= vmin <= vmax <= 255, got {vmin}, {vmax}")
    head = HEADER.pack(MAGIC, vmax, KIND_HELLO, _check_m(m), 0, 0, 0)
    return head + _HELLO.pack(_check_rate(rate), vmin, vmax, 0)


def pack_welcome(m: int, rate: float, version: int) -> bytes:
    """The bench's answer to an accepted hello (32 bytes, in the negotiated version).

    Parameters
    ----------
    m : int
        The bench's number of inputs/outputs.
    rate : float
        The bench's sampling rate in Hz.
    version : int
        The negotiated protocol version.

    Returns
    -------
    bytes
    """
    return HEADER.pack(MAGIC, version, KIND_WELCOME, _check_m(m), 0, 0, 0) + _F64.pack(
        _check_rate(rate)
    )


def pack_error(code: int, m: int, rate: float, seq: int = 0) -> bytes:
    """The bench's refusal of a hello (40 bytes; layout fixed for every version).

    Parameters
    ----------
    code : int
        ``ERR_*``.
    m : int
        The bench's number of inputs/outputs.
    rate : float
        The bench's sampling rate in Hz.
    seq : int
        The ``seq`` of the refused message.

    Returns
    -------
    bytes
    """
    head = HEADER.pack(MAGIC, VERSION_MAX, KIND_ERROR, _check_m(m), seq, code, 0)
    return head + _HELLO.pack(_check_rate(rate), VERSION_MIN, VERSION_MAX, 0)


def negotiate(vmin: int, vmax: int) -> int | None:
    """The highest version in both ``[vmin, vmax]`` and this implementation's range.

    Parameters
    ----------
    vmin, vmax : int
        The peer's range.

    Returns
    -------
    int or None
        ``None`` if the ranges do not overlap.
    """
    hi = min(vmax, VERSION_MAX)
    return hi if hi >= max(vmin, VERSION_MIN) else None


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


def parse_header(data, n: int, *, any_version: bool = False) -> tuple[int, int, int, int] | None:
    """Check magic and version of a received datagram.

    Parameters
    ----------
    data : bytes-like
        The receive buffer.
    n : int
        Number of valid bytes in ``data``.
    any_version : bool
        Accept every version (for hellos and errors, whose layout is version-independent).

    Returns
    -------
    tuple of (kind, m, seq, bits) or None
        ``None`` if the datagram is shorter than the header or has the wrong magic or
        version.
    """
    if n < _HEADER_SIZE:
        return None
    magic, version, kind, m, seq, bits, _ = HEADER.unpack_from(data, 0)
    if magic != MAGIC or not (any_version or version == VERSION):
        return None
    return kind, m, seq, bits


def parse_measurement(data, n: int, m: int, y_out, u_out=None) -> tuple[int, float, int] | None:
    """Parse a measurement with exactly ``m`` outputs into ``y_out`` (and ``u_out``).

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
    u_out : numpy.ndarray, optional
        Float array of length ``m``, overwritten with ``u_applied`` on success.

    Returns
    -------
    tuple of (seq, t, status) or None
        ``None`` for a malformed datagram (wrong magic, version, kind, ``m`` or length).
    """
    whole = _MEASUREMENT.get(m)
    if whole is None:
        whole = _MEASUREMENT[m] = struct.Struct(f"<4sBBHQII{1 + 2 * m}d")
    if n != whole.size or len(data) < n:
        return None
    v = whole.unpack_from(data, 0)  # one call: this is on the loop's receive-to-send path
    if v[0] != MAGIC or v[1] != VERSION or v[2] != KIND_MEASUREMENT or v[3] != m:
        return None
    if m == 1:
        y_out[0] = v[8]
        if u_out is not None:
            u_out[0] = v[9]
    else:
        y_out[:] = v[8 : 8 + m]
        if u_out is not None:
            u_out[:] = v[8 + m :]
    return v[4], v[7], v[5]


_MEASUREMENT: dict[int, struct.Struct] = {}  # m -> the whole measurement's layout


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


def parse_hello(data, n: int) -> tuple[int, float, int, int] | None:
    """Parse a hello of any version.

    A 32-byte hello (protocol version 1, which had no version range) parses with
    ``vmin = vmax =`` its header version, so that the bench can refuse it with an error.

    Parameters
    ----------
    data : bytes-like
        The receive buffer.
    n : int
        Number of valid bytes.

    Returns
    -------
    tuple of (m, rate, vmin, vmax) or None
        ``None`` if malformed.
    """
    h = parse_header(data, n, any_version=True)
    if h is None or h[0] != KIND_HELLO or not 1 <= h[1] <= _MAX_M:
        return None
    version = data[4]
    if n == _HEADER_SIZE + 8 and version == 1:
        (rate,) = _F64.unpack_from(data, _HEADER_SIZE)
        return h[1], rate, 1, 1
    if n != _HELLO_SIZE:
        return None
    rate, vmin, vmax, _ = _HELLO.unpack_from(data, _HEADER_SIZE)
    if not 1 <= vmin <= vmax:
        return None
    return h[1], rate, vmin, vmax


def parse_welcome(data, n: int) -> tuple[int, float, int] | None:
    """Parse a welcome.

    Parameters
    ----------
    data : bytes-like
        The receive buffer.
    n : int
        Number of valid bytes.

    Returns
    -------
    tuple of (m, rate, version) or None
        ``None`` if malformed.
    """
    h = parse_header(data, n)
    if h is None or h[0] != KIND_WELCOME or n != _WELCOME_SIZE:
        return None
    (rate,) = _F64.unpack_from(data, _HEADER_SIZE)
    return h[1], rate, data[4]


def parse_error(data, n: int) -> tuple[int, int, float, int, int] | None:
    """Parse an error message of any version.

    Parameters
    ----------
    data : bytes-like
        The receive buffer.
    n : int
        Number of valid bytes.

    Returns
    -------
    tuple of (code, m, rate, vmin, vmax) or None
        ``None`` if malformed.
    """
    h = parse_header(data, n, any_version=True)
    if h is None or h[0] != KIND_ERROR or n != _HELLO_SIZE:
        return None
    rate, vmin, vmax, _ = _HELLO.unpack_from(data, _HEADER_SIZE)
    return h[3], h[1], rate, vmin, vmax
