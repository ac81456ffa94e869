"""The transport seam: every MAVLink link, whatever carries it, is bytes and a peer address.

A transport yields ``(bytes, peer)`` in (through the ``on_receive`` callback it is started with)
and takes ``send(bytes, peer)`` out; :class:`fleet.link.MavLink` runs the same code path for all
of them:

- UDP (``udpin://HOST:PORT`` listens, ``udpout://HOST:PORT`` sends to a peer first): asyncio
  datagram endpoints; a datagram may hold several frames.
- TCP server (``tcpin://HOST:PORT``) and client (``tcpout://HOST:PORT``, reconnects with back-off),
  and serial (``serial:///dev/ttyUSB0:57600``, through pyserial-asyncio; reopened with back-off
  when the device goes away): byte streams, cut into whole MAVLink frames by :class:`StreamFramer`
  before they are handed on, so a frame split at any byte boundary arrives whole.
- :func:`memory_pair`: two in-process datagram ends for tests that need no sockets.

Link URLs come in MAVSDK v3's forms and pymavlink's (:func:`parse_link_url`); both give one
validated :class:`LinkUrl`, usable as a pydantic field type (:data:`LinkUrlField`).

A transport reports its state with ``on_state("up" | "down", peer)``: a stream peer that went away
(a TCP reset, a serial device unplugged) is "down", so the vehicles heard through it fail over to
another link at once instead of after a timeout.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Protocol, cast

from fastcrc import crc16
from pydantic import BeforeValidator, PlainSerializer
from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger("fleet.transport")

Address = tuple[str, int]
Receive = Callable[[bytes, Address], None]
StateChange = Callable[[str, Address], None]  # ("up" | "down", peer)
Kind = Literal["udpin", "udpout", "tcpin", "tcpout", "serial"]

STREAM_WRITE_LIMIT_BYTES = 256 * 1024  # beyond this much unsent, frames are dropped (a slow radio)


# --- link URLs ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkUrl:
    """One link endpoint. ``host``/``port`` for UDP and TCP, ``device``/``baud`` for serial."""

    mode: Kind
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def address(self) -> Address:
        """The socket address (UDP/TCP) or ``(device, baud)`` (serial)."""
        return (self.device, self.baud) if self.mode == "serial" else (self.host, self.port)

    @property
    def is_stream(self) -> bool:
        return self.mode in ("tcpin", "tcpout", "serial")

    def __str__(self) -> str:
        if self.mode == "serial":
            return f"serial://{self.device}:{self.baud}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.mode}://{host}:{self.port}"


_BAUDS = (
    1200,
    2400,
    4800,
    9600,
    19200,
    38400,
    57600,
    111100,
    115200,
    230400,
    256000,
    460800,
    500000,
    921600,
    1000000,
    1500000,
    2000000,
    3000000,
)
_PYMAVLINK = {
    "udpin": "udpin",
    "udpout": "udpout",
    "udp": "udpin",
    "tcp": "tcpout",
    "tcpin": "tcpin",
    "tcpout": "tcpout",
}


def _host_port(text: str, rest: str, mode: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    host = host.strip("[]")
    low = 0 if mode in ("udpin", "tcpin") else 1  # a listening port 0: any free port
    if not sep or not host or not port.isdigit() or not low <= int(port) <= 65535:
        raise ValueError(f"link {text!r}: expected {mode}://HOST:PORT with a port in {low}..65535")
    return host, int(port)


def _serial(text: str, device: str, baud: str) -> LinkUrl:
    if not device or not device.startswith("/") and not re.fullmatch(r"COM\d+", device):
        raise ValueError(f"link {text!r}: expected a serial device path such as /dev/ttyUSB0")
    if not baud.isdigit():
        raise ValueError(
            f"link {text!r}: the baud rate is required (serial://{device or '/dev/ttyUSB0'}:57600)"
        )
    if int(baud) not in _BAUDS:
        raise ValueError(
            f"link {text!r}: baud {baud} is not a serial rate "
            f"({', '.join(map(str, _BAUDS[:9]))}, ...)"
        )
    return LinkUrl("serial", device=device, baud=int(baud))


def parse_link_url(text: str) -> LinkUrl:
    """Parse a link URL in MAVSDK v3's forms (``udpin://HOST:PORT``, ``udpout://``, ``tcpin://``,
    ``tcpout://``, ``serial:///dev/ttyUSB0:57600``) or pymavlink's (``udpin:HOST:PORT``,
    ``udpout:``, ``udp:`` (= udpin), ``tcp:`` (a client), ``tcpin:``, ``/dev/ttyUSB0,57600``).
    Raises ``ValueError`` naming the text and what was expected."""
    if isinstance(text, LinkUrl):
        return text
    if not isinstance(text, str):
        raise ValueError(f"link {text!r}: expected a URL string")
    t = text.strip()
    m = re.fullmatch(r"serial://(/?[^:,]*)(?::(\S*))?", t) or re.fullmatch(
        r"serial:(/[^:,]*)[:,](\S*)", t
    )
    if m:
        return _serial(text, m.group(1), m.group(2) or "")
    if t.startswith("/") or re.fullmatch(r"COM\d+(,\d*)?", t):
        device, _, baud = t.partition(",")
        return _serial(text, device, baud)
    scheme, sep, rest = t.partition("://")
    if sep:
        if scheme not in ("udpin", "udpout", "tcpin", "tcpout"):
            raise ValueError(
                f"link {text!r}: unknown scheme {scheme!r} (udpin, udpout, tcpin, tcpout, serial)"
            )
        return LinkUrl(scheme, *_host_port(text, rest, scheme))  # type: ignore[arg-type]
    scheme, sep, rest = t.partition(":")
    if sep and scheme in _PYMAVLINK:
        mode = _PYMAVLINK[scheme]
        return LinkUrl(mode, *_host_port(text, rest, mode))  # type: ignore[arg-type]
    raise ValueError(
        f"link {text!r}: expected udpin://HOST:PORT, udpout://HOST:PORT, tcpin://HOST:PORT, "
        "tcpout://HOST:PORT or serial:///dev/DEVICE:BAUD (or pymavlink's udpin:/udpout:/tcp:/"
        "tcpin:/DEVICE,BAUD)"
    )


#: A pydantic field type: accepts either URL form, holds a :class:`LinkUrl`, serialises canonically.
LinkUrlField = Annotated[
    LinkUrl, BeforeValidator(parse_link_url), PlainSerializer(str, return_type=str)
]


# --- stream framing ----------------------------------------------------------------------------

_V2, _V1 = mavlink2.PROTOCOL_MARKER_V2, mavlink2.PROTOCOL_MARKER_V1


def _crc_extra(msgid: int) -> int | None:
    cls = mavlink2.mavlink_map.get(msgid)
    return None if cls is None else cls.crc_extra


class StreamFramer:
    """Cuts a byte stream into whole MAVLink 1/2 frames.

    Bytes before a start marker are skipped (counted in :attr:`skipped_bytes`); a candidate whose
    CRC does not match, or whose message id is not in the dialect (so its CRC cannot be checked),
    is a start marker inside noise and is skipped one byte at a time, so a real frame right after
    noise is still found.
    """

    __slots__ = ("_buf", "skipped_bytes", "bad_crc", "unknown")

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped_bytes = 0
        self.bad_crc = 0
        self.unknown = 0

    def feed(self, data: bytes) -> list[bytes]:
        """Add ``data``; the whole frames it completes, in order."""
        buf = self._buf
        buf += data
        out: list[bytes] = []
        i, n = 0, len(buf)
        while i < n:
            b = buf[i]
            if b != _V2 and b != _V1:
                j = min((k for k in (buf.find(_V2, i), buf.find(_V1, i)) if k >= 0), default=n)
                self.skipped_bytes += j - i
                i = j
                continue
            if b == _V2:
                if n - i < 10:
                    break
                size = 12 + buf[i + 1] + (13 if buf[i + 2] & mavlink2.MAVLINK_IFLAG_SIGNED else 0)
                msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
                crc_end = i + 10 + buf[i + 1]
            else:
                if n - i < 6:
                    break
                size = 8 + buf[i + 1]
                msgid = buf[i + 5]
                crc_end = i + 6 + buf[i + 1]
            if n - i < size:
                break
            extra = _crc_extra(msgid)
            if (
                extra is None
            ):  # not a message we know: noise that looked like a start (or undecodable)
                self.unknown += 1
                self.skipped_bytes += 1
                i += 1
                continue
            crc = crc16.mcrf4xx(bytes([extra]), crc16.mcrf4xx(bytes(buf[i + 1 : crc_end])))
            if crc != buf[crc_end] | buf[crc_end + 1] << 8:
                self.bad_crc += 1
                self.skipped_bytes += 1
                i += 1
                continue
            out.append(bytes(buf[i : i + size]))
            i += size
        del buf[:i]
        return out


# --- the seam ----------------------------------------------------------------------------------


@dataclass
class TransportStats:
    """What one transport carried (frames: datagrams for UDP, whole frames for streams)."""

    rx_frames: int = 0
    rx_bytes: int = 0
    tx_frames: int = 0
    tx_bytes: int = 0
    errors: int = 0
    reconnects: int = 0
    dropped_tx: int = 0  # nowhere to send (stream down) or the stream's buffer is full


class Transport(Protocol):
    """What :class:`fleet.link.MavLink` needs from any link."""

    url: LinkUrl | None
    local_address: Address
    stats: TransportStats

    async def start(self, on_receive: Receive, on_state: StateChange) -> None:
        """Open (raises ``OSError`` when it cannot, e.g. a port in use) and start delivering."""
        ...

    def send(self, data: bytes, peer: Address) -> None:
        """Send one frame (or datagram) to ``peer``; never blocks, never raises for a dead peer."""
        ...

    def default_peers(self) -> list[Address]:
        """Where to send when no vehicle is known yet (a udpout peer, a connected stream)."""
        ...

    def close(self) -> None: ...


def _ignore_receive(data: bytes, peer: Address) -> None:
    pass


def _ignore_state(what: str, peer: Address) -> None:
    pass


UDP_READS_PER_WAKEUP = 256  # datagrams read per readiness event (one epoll round trip for a burst)
UDP_RCVBUF_BYTES = 4 * 1024 * 1024


class UdpTransport:
    """``udpin`` (bind there, answer whoever sends) or ``udpout`` (bind anywhere, send to the peer
    first). ``peers``: extra udpout peers sharing the socket (the ``[mavlink] peers`` shorthand).

    A non-blocking socket watched with ``loop.add_reader``; each wake-up drains up to
    :data:`UDP_READS_PER_WAKEUP` datagrams, where asyncio's datagram transport pays one selector
    round trip per datagram (about half the cost of a small MAVLink message). Sends never block:
    a full socket buffer drops the datagram and counts it."""

    def __init__(
        self, url: LinkUrl | None, *, bind: Address | None = None, peers: tuple[Address, ...] = ()
    ):
        self.url = url
        if bind is None:
            bind = url.address if url is not None and url.mode == "udpin" else ("0.0.0.0", 0)
        self._bind = bind
        self._wanted_peers = list(peers) + (
            [url.address] if url is not None and url.mode == "udpout" else []
        )
        self._peers: list[Address] = []
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.local_address: Address = bind
        self.stats = TransportStats()
        self.on_receive: Receive = _ignore_receive

    async def start(self, on_receive: Receive, on_state: StateChange) -> None:
        self.on_receive = on_receive
        loop = self._loop = asyncio.get_running_loop()
        try:
            infos = await loop.getaddrinfo(self._bind[0], self._bind[1], type=socket.SOCK_DGRAM)
            family, _, _, _, sockaddr = infos[0]
            # peers resolved once here: a hostname in sendto would resolve (and block) on every send
            self._peers = []
            for host, port in self._wanted_peers:
                pi = await loop.getaddrinfo(host, port, family=family, type=socket.SOCK_DGRAM)
                # an AF_INET/AF_INET6 sockaddr: (host, port, ...)
                self._peers.append(cast(Address, (pi[0][4][0], pi[0][4][1])))
        except socket.gaierror as e:
            raise OSError(e.errno, f"cannot resolve: {e.strerror}") from None
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
            sock.bind(sockaddr)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        name = sock.getsockname()
        self.local_address = (name[0], name[1])
        loop.add_reader(sock.fileno(), self._read_ready)

    def _read_ready(self) -> None:
        sock = self._sock
        if sock is None:
            return
        stats, deliver = self.stats, self.on_receive
        recv = sock.recvfrom
        for _ in range(UDP_READS_PER_WAKEUP):
            try:
                data, addr = recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except (
                OSError
            ) as e:  # e.g. ICMP port unreachable from a peer, reported on the next read
                stats.errors += 1
                log.debug("udp %s: %s", self.url, e)
                continue
            stats.rx_frames += 1
            stats.rx_bytes += len(data)
            try:
                deliver(data, (addr[0], addr[1]))
            except Exception:  # the receiver's bug must not stop the rest of the burst
                stats.errors += 1
                log.exception("udp %s: receiver failed on a datagram from %s", self.url, addr)

    def send(self, data: bytes, peer: Address) -> None:
        sock = self._sock
        if sock is None:
            self.stats.dropped_tx += 1
            return
        try:
            sock.sendto(data, peer)
        except (BlockingIOError, InterruptedError):
            self.stats.dropped_tx += 1
            return
        except (
            OSError
        ) as e:  # unreachable network, a refused port: counted, never raised at the caller
            self.stats.errors += 1
            log.debug("udp %s: send to %s: %s", self.url, peer, e)
            return
        self.stats.tx_frames += 1
        self.stats.tx_bytes += len(data)

    def default_peers(self) -> list[Address]:
        return list(self._peers)

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(sock.fileno())
            sock.close()


class _Stream:
    """One connected byte stream: frames in through a :class:`StreamFramer`, bytes out."""

    def __init__(
        self,
        owner: _StreamTransport,
        peer: Address,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
    ):
        self.owner, self.peer, self.reader, self.writer = owner, peer, reader, writer
        self.framer = StreamFramer()

    async def pump(self) -> None:
        """Read until the stream ends (EOF, reset, device gone)."""
        o = self.owner
        try:
            while True:
                data = await self.reader.read(65536)
                if not data:
                    return
                o.stats.rx_bytes += len(data)
                for frame in self.framer.feed(data):
                    o.stats.rx_frames += 1
                    o.on_receive(frame, self.peer)
        except (OSError, asyncio.IncompleteReadError) as e:
            o.stats.errors += 1
            log.info("%s: %s lost: %s", o.url, self.peer, e)

    def write(self, data: bytes) -> bool:
        w = self.writer
        if w.is_closing() or w.transport.get_write_buffer_size() > STREAM_WRITE_LIMIT_BYTES:
            return False
        w.write(data)
        return True

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.writer.close()


class _StreamTransport:
    """Common part of the stream transports: connections by peer, sends, state reports."""

    def __init__(self, url: LinkUrl):
        self.url: LinkUrl | None = url
        self.local_address: Address = url.address
        self.stats = TransportStats()
        self.streams: dict[Address, _Stream] = {}
        self.on_receive: Receive = _ignore_receive
        self.on_state: StateChange = _ignore_state
        self._tasks: set[asyncio.Task] = set()
        self._closed = False

    def _spawn(self, coro: Any, name: str) -> asyncio.Task:
        t = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)
        return t

    def _register(self, stream: _Stream) -> _Stream:
        self.streams[stream.peer] = stream
        self.on_state("up", stream.peer)
        return stream

    async def _serve(self, stream: _Stream) -> None:
        """Pump a registered stream until it ends; then it is "down"."""
        try:
            await stream.pump()
        finally:
            stream.close()
            if self.streams.get(stream.peer) is stream:
                del self.streams[stream.peer]
            if not self._closed:
                self.on_state("down", stream.peer)

    def send(self, data: bytes, peer: Address) -> None:
        s = self.streams.get(peer)
        if s is None or not s.write(data):
            self.stats.dropped_tx += 1
            return
        self.stats.tx_frames += 1
        self.stats.tx_bytes += len(data)

    def default_peers(self) -> list[Address]:
        return list(self.streams)

    def close(self) -> None:
        self._closed = True
        for s in list(self.streams.values()):
            s.close()
        for t in list(self._tasks):
            t.cancel()


class TcpServerTransport(_StreamTransport):
    """``tcpin://HOST:PORT``: accepts any number of clients (each its own peer)."""

    def __init__(self, url: LinkUrl):
        super().__init__(url)
        self._server: asyncio.base_events.Server | None = None

    async def start(self, on_receive: Receive, on_state: StateChange) -> None:
        self.on_receive, self.on_state = on_receive, on_state
        assert self.url is not None

        async def accept(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            p = writer.get_extra_info("peername")
            try:
                await self._serve(self._register(_Stream(self, (p[0], p[1]), reader, writer)))
            except asyncio.CancelledError:  # closing: the connection goes with the server
                pass

        self._server = await asyncio.start_server(accept, self.url.host, self.url.port)
        sock = self._server.sockets[0].getsockname()
        self.local_address = (sock[0], sock[1])

    def close(self) -> None:
        super().close()
        if self._server is not None:
            self._server.close()
            self._server = None


class _ReconnectingTransport(_StreamTransport):
    """A stream we open ourselves (TCP client, serial device) and reopen with back-off."""

    backoff_min_s = 0.1
    backoff_max_s = 5.0

    async def _connect(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        raise NotImplementedError

    async def start(self, on_receive: Receive, on_state: StateChange) -> None:
        self.on_receive, self.on_state = on_receive, on_state
        assert self.url is not None
        first = await self._connect()  # the first open fails loudly (a wrong device, nobody there)
        stream = self._register(_Stream(self, self.url.address, *first))  # sends work from now on
        self._spawn(self._run(stream), name=f"link {self.url}")

    async def _run(self, stream: _Stream | None) -> None:
        assert self.url is not None
        backoff = self.backoff_min_s
        while not self._closed:
            if stream is None:
                try:
                    async with asyncio.timeout(max(1.0, backoff)):
                        conn = await self._connect()
                except (TimeoutError, OSError) as e:
                    self.stats.errors += 1
                    log.debug("%s: reopen failed: %s; next try in %.1f s", self.url, e, backoff)
                    await asyncio.sleep(backoff)
                    backoff = min(self.backoff_max_s, backoff * 2)
                    continue
                self.stats.reconnects += 1
                log.info("%s: reopened", self.url)
                backoff = self.backoff_min_s
                stream = self._register(_Stream(self, self.url.address, *conn))
            await self._serve(stream)
            stream = None
            if not self._closed:
                log.warning("%s: link lost; reopening with back-off", self.url)
                await asyncio.sleep(backoff)


class TcpClientTransport(_ReconnectingTransport):
    """``tcpout://HOST:PORT``: connects (e.g. to SITL's 5760) and reconnects with back-off. Nobody
    listening yet at start-up is not an error (the simulator may start after us): it keeps
    trying."""

    async def start(self, on_receive: Receive, on_state: StateChange) -> None:
        try:
            await super().start(on_receive, on_state)
        except OSError as e:
            log.warning("%s: %s; connecting with back-off", self.url, e.strerror or e)
            self.stats.errors += 1
            self._spawn(self._run(None), name=f"link {self.url}")

    async def _connect(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        assert self.url is not None
        return await asyncio.open_connection(self.url.host, self.url.port)


class SerialTransport(_ReconnectingTransport):
    """``serial://DEVICE:BAUD`` through pyserial-asyncio (a telemetry radio, a pty in tests)."""

    async def _connect(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        import serial
        import serial_asyncio

        assert self.url is not None
        try:
            return await serial_asyncio.open_serial_connection(
                url=self.url.device, baudrate=self.url.baud
            )
        except serial.SerialException as e:
            raise OSError(f"{self.url.device}: {e}") from None


TransportFactory = Callable[[LinkUrl], Transport]


def open_transport(url: LinkUrl) -> Transport:
    """The default factory: the real transport of ``url``'s kind (not started yet)."""
    if url.mode in ("udpin", "udpout"):
        return UdpTransport(url)
    if url.mode == "tcpin":
        return TcpServerTransport(url)
    if url.mode == "tcpout":
        return TcpClientTransport(url)
    return SerialTransport(url)


# --- in memory ---------------------------------------------------------------------------------


class MemoryTransport:
    """One end of :func:`memory_pair`: datagrams delivered on the event loop's next turn, as a
    socket would. :meth:`kill` simulates a link that died (both ends report the peer down)."""

    def __init__(self, address: Address, url: LinkUrl | None = None):
        self.url = url
        self.local_address = address
        self.stats = TransportStats()
        self.other: MemoryTransport | None = None
        self.on_receive: Receive = _ignore_receive
        self.on_state: StateChange = _ignore_state
        self.alive = True
        self.drop: Callable[[bytes], bool] | None = None  # a loss filter on what this end sends

    async def start(self, on_receive: Receive, on_state: StateChange) -> None:
        self.on_receive, self.on_state = on_receive, on_state

    def _deliver(self, data: bytes, src: Address) -> None:
        if self.alive:
            self.stats.rx_frames += 1
            self.stats.rx_bytes += len(data)
            self.on_receive(data, src)

    def send(self, data: bytes, peer: Address) -> None:
        o = self.other
        if (
            not self.alive
            or o is None
            or peer != o.local_address
            or (self.drop and self.drop(data))
        ):
            self.stats.dropped_tx += 1
            return
        self.stats.tx_frames += 1
        self.stats.tx_bytes += len(data)
        asyncio.get_running_loop().call_soon(o._deliver, bytes(data), self.local_address)

    def default_peers(self) -> list[Address]:
        return [self.other.local_address] if self.other is not None and self.alive else []

    def kill(self) -> None:
        """The link dies: nothing more in or out; both ends see their peer down."""
        for end in (self, self.other):
            if end is not None and end.alive:
                end.alive = False
                peer = end.other.local_address if end.other is not None else ("", 0)
                end.on_state("down", peer)

    def close(self) -> None:
        self.alive = False


def memory_pair(
    a: Address = ("mem-a", 1), b: Address = ("mem-b", 2)
) -> tuple[MemoryTransport, MemoryTransport]:
    """Two connected in-memory ends, addressed ``a`` and ``b``."""
    ta, tb = MemoryTransport(a), MemoryTransport(b)
    ta.other, tb.other = tb, ta
    return ta, tb
