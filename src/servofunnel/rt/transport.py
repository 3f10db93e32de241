"""UDP transport of the real-time loop: addresses, one socket, one receive loop, deadlines.

Both sides (:mod:`~servofunnel.rt.loop`, :mod:`~servofunnel.rt.server`) use
:class:`Endpoint`: an *unconnected* UDP socket that sends to one peer and accepts
datagrams from any port of the peer's host (``docs/rt-protocol.md``, "Addresses"; benches
in LabVIEW or Simulink often reply from another port than the one they listen on).
Datagrams from other hosts are counted as ``foreign`` and never handed on.

:meth:`Endpoint.receive_until` is the one select/receive loop: it hands every datagram to
a callback until the callback says stop or an absolute ``perf_counter_ns`` deadline
passes (``select`` has microsecond timeouts; a socket timeout would round up to
milliseconds). :func:`wait_until` sleeps to just before a deadline and then spins,
optionally polling the socket while it spins, so that a spinning side is not deaf.
"""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Callable

from servofunnel.errors import UserError

__all__ = ["Endpoint", "RTRunError", "parse_udp_address", "resolve_ipv4", "wait_until"]

_RECV_BYTES = 2048


class RTRunError(UserError):
    """A real-time option is out of range, an address is malformed or cannot be bound
    (the message names the option and the accepted values)."""


def parse_udp_address(text: str, *, name: str = "--bench") -> tuple[str, int]:
    """Parse ``udp://HOST:PORT`` or ``HOST:PORT``.

    Parameters
    ----------
    text : str
        The address.
    name : str
        Option name for the error message.

    Returns
    -------
    tuple of (str, int)

    Raises
    ------
    RTRunError
        If the address is not of that form or the port is outside 0..65535.
    """
    s = text[len("udp://") :] if text.startswith("udp://") else text
    host, sep, port = s.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise RTRunError(f"{name}: expected udp://HOST:PORT with PORT in 0..65535, got {text!r}")
    return host.strip("[]"), int(port)


def resolve_ipv4(host: str, *, name: str) -> str:
    """The IPv4 address of ``host``.

    Parameters
    ----------
    host : str
        Host name or address.
    name : str
        Option that named it (for the error message).

    Returns
    -------
    str

    Raises
    ------
    RTRunError
        If the name cannot be resolved.
    """
    try:
        return socket.gethostbyname(host)
    except OSError as exc:
        raise RTRunError(f"{name}: cannot resolve host {host!r} ({exc})") from None


def wait_until(deadline_ns: int, spin_ns: int, poll: Callable[[], object] | None = None) -> int:
    """Sleep until ``spin_ns`` before an absolute ``perf_counter_ns`` deadline, then spin.

    Parameters
    ----------
    deadline_ns : int
        Absolute deadline (``time.perf_counter_ns`` clock).
    spin_ns : int
        Length of the final busy-wait in ns (>= 0).
    poll : callable, optional
        Called repeatedly while spinning (e.g. :meth:`Endpoint.drain`), so that datagrams
        arriving during the spin are handled at once.

    Returns
    -------
    int
        The time of return (>= ``deadline_ns``).
    """
    now = time.perf_counter_ns()
    rem = deadline_ns - now - spin_ns
    if rem > 0:
        time.sleep(rem * 1e-9)
    now = time.perf_counter_ns()
    while now < deadline_ns:
        if poll is not None:
            poll()
        now = time.perf_counter_ns()
    return now


class Endpoint:
    """A bound, non-blocking UDP socket with one peer.

    Parameters
    ----------
    bind : tuple of (str, int)
        Local address (port 0: a free port).
    name : str
        Option that set ``bind`` (for error messages).

    Attributes
    ----------
    sock : socket.socket
    buf : bytearray
        The receive buffer (2048 bytes), valid for ``nbytes`` after a receive.
    peer : tuple of (str, int) or None
        Where :meth:`send` sends to.
    peer_ip : str or None
        Datagrams are accepted only from this IPv4 address (any port, unless
        :attr:`exact_port`).
    exact_port : bool
        Accept datagrams only from the peer's exact port.
    on_foreign : callable, optional
        Called with ``(nbytes, addr)`` for each datagram from elsewhere (after counting it),
        e.g. to log a hello from an intruder.
    foreign : int
        Datagrams received from other hosts (dropped).
    last_addr : tuple
        Source address of the last datagram handed on.

    Raises
    ------
    RTRunError
        If the address cannot be bound (e.g. the port is in use).
    """

    def __init__(self, bind: tuple[str, int], *, name: str = "--bind"):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise RTRunError(
                f"{name}: cannot bind udp://{bind[0]}:{bind[1]} "
                f"({exc.strerror or exc}); choose another port, or port 0 for a free one"
            ) from None
        self.sock.setblocking(False)
        self.buf = bytearray(_RECV_BYTES)
        self.peer: tuple[str, int] | None = None
        self.peer_ip: str | None = None
        self.foreign = 0
        self.exact_port = False
        self.on_foreign: Callable[[int, tuple], object] | None = None
        self.last_addr: tuple = ("", 0)
        self._fds = (self.sock,)

    @property
    def address(self) -> tuple[str, int]:
        """The bound local address."""
        return self.sock.getsockname()

    def set_peer(self, addr: tuple[str, int], *, name: str = "--bench") -> None:
        """Send to ``addr``; accept datagrams from any port of its host.

        Parameters
        ----------
        addr : tuple of (str, int)
            The peer.
        name : str
            Option that set it (for error messages).
        """
        self.peer_ip = resolve_ipv4(addr[0], name=name)
        self.peer = (self.peer_ip, int(addr[1]))

    def send(self, data) -> bool:
        """Send to the peer; return False if the peer's port refused it (ICMP).

        Parameters
        ----------
        data : bytes-like
            The datagram.
        """
        try:
            self.sock.sendto(data, self.peer)
            return True
        except (ConnectionRefusedError, BlockingIOError):
            return False

    def recv(self) -> int:
        """Receive one pending datagram from the peer's host into :attr:`buf`.

        Returns
        -------
        int
            Its size, or -1 if nothing (from the peer's host) is pending.
        """
        while True:
            try:
                nb, addr = self.sock.recvfrom_into(self.buf)
            except (BlockingIOError, ConnectionRefusedError, InterruptedError):
                return -1
            if self.peer_ip is not None and (
                addr[0] != self.peer_ip or (self.exact_port and addr[1] != self.peer[1])
            ):
                self.foreign += 1
                if self.on_foreign is not None:
                    self.on_foreign(nb, addr)
                continue
            self.last_addr = addr
            return nb

    def receive_until(self, deadline_ns: int, handle: Callable[[int, int], bool]) -> bool:
        """Hand datagrams to ``handle(nbytes, t_recv_ns)`` until it returns True or the
        deadline passes.

        Parameters
        ----------
        deadline_ns : int
            Absolute ``perf_counter_ns`` deadline.
        handle : callable
            Called with the size of the datagram in :attr:`buf` and its arrival time.

        Returns
        -------
        bool
            True if ``handle`` ended the wait, False at the deadline.
        """
        fds = self._fds
        while True:
            rem = deadline_ns - time.perf_counter_ns()
            if rem <= 0:
                return False
            if not select.select(fds, (), (), rem * 1e-9)[0]:
                return False
            nb = self.recv()
            if nb >= 0 and handle(nb, time.perf_counter_ns()):
                return True

    def drain(self, handle: Callable[[int, int], bool]) -> bool:
        """Hand every datagram already pending to ``handle`` (no waiting).

        Parameters
        ----------
        handle : callable
            As for :meth:`receive_until`.

        Returns
        -------
        bool
            True if ``handle`` returned True (the remaining datagrams stay queued).
        """
        while True:
            nb = self.recv()
            if nb < 0:
                return False
            if handle(nb, time.perf_counter_ns()):
                return True

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()
