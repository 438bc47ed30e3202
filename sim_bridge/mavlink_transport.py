"""The links of a vehicle's endpoint: each one MAVLink channel (own encoder and sequence numbers,
stream schedule, parser, counters), over UDP (:class:`UdpLink`) or TCP (:class:`TcpListener`,
one :class:`TcpLink` per accepted client). Every received byte goes through
:class:`~sim_bridge.mavlink_framing.FrameScanner`; each rejection is counted by reason in
:attr:`Link.rejected` (and, rate limited, reported in a STATUSTEXT and the log)."""

from __future__ import annotations

import errno
import logging
import os
import socket
import time
from collections import Counter
from typing import TYPE_CHECKING, Any

os.environ.setdefault("MAVLINK20", "1")  # for any mavutil import after us: MAVLink 2 framing

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402  (after MAVLINK20)

from companion.mavsign import configure_sender  # noqa: E402
from sim_bridge.mavlink_framing import FrameScanner  # noqa: E402
from sim_bridge.mavlink_streams import STREAM_RATES_HZ, StreamSchedule, _Stream  # noqa: E402

if TYPE_CHECKING:
    from sim_bridge.mavlink_link import VehicleEndpoint

log = logging.getLogger(__name__)

MAV = mavlink2

#: STATUSTEXT severities (MAV_SEVERITY).
SEVERITY_CRITICAL = 2
SEVERITY_WARNING = 4
SEVERITY_INFO = 6

#: Largest UDP payload the links send (several MAVLink frames per datagram up to this).
UDP_PAYLOAD_MAX = 1400
#: Unsent TCP bytes kept per client before dropping (a client that stopped reading).
TCP_BACKLOG_MAX = 512 * 1024
#: A STATUSTEXT about the same rejection reason at most this often per link, s (sim time).
STATUSTEXT_PERIOD_S = 1.0


class Link(StreamSchedule):
    """One MAVLink channel of a vehicle: encoder (own sequence), stream schedule, parser,
    counters. Subclasses provide the transport (:meth:`poll`, :meth:`_transmit`).

    ``stats``: traffic counters (``rx_messages``, ``tx_messages``, ``setpoints``, ...);
    ``rejected``: every rejection by reason (framing and message level).
    """

    datagram = True

    def __init__(self, endpoint: VehicleEndpoint, name: str, mode: str) -> None:
        if mode not in STREAM_RATES_HZ:
            raise ValueError(f"unknown link mode {mode!r}")
        self.endpoint = endpoint
        self.name = name
        self.mode = mode
        self.mav = MAV.MAVLink(self, srcSystem=endpoint.sysid, srcComponent=endpoint.compid)
        self.stats: Counter = Counter()
        self.rejected: Counter = Counter()
        self.scanner = FrameScanner(self.rejected, MAV.MAVLink(None, 0, 0))
        self.streams: dict[int, _Stream] = {}
        for msg_id, hz in endpoint.stream_rates[mode].items():
            self.streams[msg_id] = _Stream(msg_id, 1.0 / hz, 1.0 / hz, 0.0)
        self._next_any = 0.0  # earliest next_due of all streams
        self.param_queue: list[int] = []
        self._pending: list[bytes] = []
        self._last_text: dict[str, float] = {}
        #: MAVLink signal loss of this link injected (MAV_CMD_INJECT_FAILURE, instance >= 1):
        #: nothing is received or sent (counted in ``stats["rx_blocked"]`` / ``["tx_blocked"]``)
        self.cut = False
        self.link_id = endpoint.next_link_id()
        self.sign_with(endpoint.verifier.key)
        self.sock: socket.socket

    def sign_with(self, key: bytes | None, initial_timestamp: int = 0) -> None:
        """Sign what this link sends with ``key`` (None: unsigned)."""
        configure_sender(self.mav, key, self.link_id, time.time)
        if key is not None:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, int(initial_timestamp))

    # --- output --------------------------------------------------------------------------
    def write(self, buf: bytes) -> None:
        """pymavlink's ``MAVLink.send`` writes here: queue for the next :meth:`flush`."""
        self._pending.append(bytes(buf))

    def send(self, msg: Any) -> None:
        try:
            self.mav.send(msg)
        except Exception as exc:  # noqa: BLE001 - a value that does not pack: count, go on
            self.stats["encode_errors"] += 1
            log.debug("%s: cannot encode %s: %s", self.name, msg.get_type(), exc)
            return
        self.stats["tx_messages"] += 1

    def send_raw(self, frame: bytes) -> None:
        self._pending.append(frame)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.stats["tx_messages"] += 1

    def statustext(self, text: str, severity: int = SEVERITY_WARNING, key: str = "") -> None:
        """A STATUSTEXT (at most one per ``key`` per :data:`STATUSTEXT_PERIOD_S`)."""
        now = self.endpoint.sim.now_s()
        k = key or text
        last = self._last_text.get(k)
        if last is not None and now - last < STATUSTEXT_PERIOD_S:
            return
        self._last_text[k] = now
        self.send(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def reject(self, reason: str, detail: str = "") -> None:
        """Count a rejection (and log the first of each reason)."""
        if self.rejected[reason] == 0:
            log.warning(
                "vehicle %d %s: rejected (%s) %s", self.endpoint.sysid, self.name, reason, detail
            )
        self.rejected[reason] += 1

    def flush(self) -> None:
        """Send what is queued, several frames per datagram."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        if self.cut:
            self.stats["tx_blocked"] += len(pending)
            return
        if not self.datagram:
            self._transmit(b"".join(pending))
            return
        chunk: list[bytes] = []
        size = 0
        for frame in pending:
            if size + len(frame) > UDP_PAYLOAD_MAX and chunk:
                self._transmit(b"".join(chunk))
                chunk, size = [], 0
            chunk.append(frame)
            size += len(frame)
        if chunk:
            self._transmit(b"".join(chunk))

    def _transmit(self, data: bytes) -> None:
        raise NotImplementedError

    # --- input ---------------------------------------------------------------------------
    def _handle_bytes(self, data: bytes) -> None:
        self.stats["rx_bytes"] += len(data)
        for msg in self.scanner.feed(data, datagram=self.datagram):
            self.endpoint.handle(self, msg)

    def poll(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class UdpLink(Link):
    """A UDP link bound to ``bind``, sending to ``remote`` until someone sends to it; then it
    replies to whichever address last sent to it."""

    datagram = True

    def __init__(
        self,
        endpoint: VehicleEndpoint,
        name: str,
        mode: str,
        bind: tuple[str, int],
        remote: tuple[str, int],
    ) -> None:
        super().__init__(endpoint, name, mode)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        except OSError:
            pass
        sock.bind(bind)
        sock.setblocking(False)
        self.sock = sock
        self.default_remote = remote
        self.remote = remote

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def poll(self) -> None:
        for _ in range(256):  # bounded: never starve the physics
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ECONNREFUSED from an earlier send: ignore
                if exc.errno not in (errno.ECONNREFUSED, errno.ECONNRESET):
                    self.stats["rx_errors"] += 1
                continue
            self.remote = addr
            self._handle_bytes(data)

    def _transmit(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.remote)
            self.stats["tx_bytes"] += len(data)
        except (BlockingIOError, InterruptedError):
            self.stats["tx_dropped"] += 1
        except OSError:
            self.stats["tx_errors"] += 1


class TcpLink(Link):
    """One accepted TCP client (``tcpin``): a byte stream, onboard stream rates."""

    datagram = False

    def __init__(
        self, endpoint: VehicleEndpoint, sock: socket.socket, peer: tuple[str, int]
    ) -> None:
        super().__init__(endpoint, f"tcp {peer[0]}:{peer[1]}", "onboard")
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock
        self.peer = peer
        self._backlog = bytearray()
        self.closed = False

    def poll(self) -> None:
        for _ in range(64):
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop()
                return
            if not data:
                self._drop()
                return
            self._handle_bytes(data)

    def _transmit(self, data: bytes) -> None:
        if self.closed:
            return
        self._backlog += data
        try:
            n = self.sock.send(self._backlog)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            self._drop()
            return
        self.stats["tx_bytes"] += n
        del self._backlog[:n]
        if len(self._backlog) > TCP_BACKLOG_MAX:
            self.stats["tx_dropped"] += len(self._backlog)
            self._backlog.clear()

    def _drop(self) -> None:
        if not self.closed:
            self.closed = True
            log.info("vehicle %d: TCP client %s gone", self.endpoint.sysid, self.peer)
            self.endpoint.closed_rejected.update(self.rejected)
            self.endpoint.remove_link(self)


class TcpListener:
    """A listening TCP socket (``tcpin``-style): every client becomes a :class:`TcpLink`."""

    def __init__(self, endpoint: VehicleEndpoint, bind: tuple[str, int]) -> None:
        self.endpoint = endpoint
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(bind)
        sock.listen(8)
        sock.setblocking(False)
        self.sock = sock

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def poll(self) -> None:
        for _ in range(8):
            try:
                conn, peer = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            link = TcpLink(self.endpoint, conn, peer)
            self.endpoint.links.append(link)
            self.endpoint.version += 1
            log.info("vehicle %d: TCP client %s connected", self.endpoint.sysid, peer)

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass
