"""One asyncio MAVLink 2 endpoint for a whole fleet: the only module with sockets.

pymavlink is the codec (parse and pack); the socket is asyncio's, behind a small transport seam
(:class:`UdpTransport` for real UDP, :class:`MemoryNetwork` for in-process unit tests), as httpx
does for HTTP. Replies go to the address each (system, component) was last heard from; one
(system, component) heard from two addresses at once is flagged as a conflict and keeps its first
address until that one falls silent.

Nothing heard over the air raises: every frame that cannot be used is dropped and counted, in
:attr:`MavLink.counters` and per peer address, with the reason.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Literal, Protocol

os.environ.setdefault("MAVLINK20", "1")  # before any pymavlink import: MAVLink 2 everywhere

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from .fastpack import pack as fast_pack  # noqa: E402
from .signing import Signer, SigningKey, Verifier, timestamp_now  # noqa: E402

log = logging.getLogger("fleet.link")

Address = tuple[str, int]
Message = Any  # a pymavlink MAVLink_message
Handler = Callable[[Message, Address, float], None]

MAV_COMP_ID_MISSIONPLANNER = 190
MAVLINK_IFLAG_SIGNED = 0x01


# --- endpoints ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Endpoint:
    """``udpin:HOST:PORT`` (listen there; vehicles send to it) or ``udpout:HOST:PORT`` (a peer
    we send to first)."""

    mode: Literal["udpin", "udpout"]
    host: str
    port: int

    @property
    def address(self) -> Address:
        return (self.host, self.port)

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_endpoint(text: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` (``udpin://HOST:PORT`` also accepted)."""
    t = text.strip()
    for mode in ("udpin", "udpout"):
        for sep in ("://", ":"):
            if t.startswith(mode + sep):
                rest = t[len(mode) + len(sep):]
                host, _, port = rest.rpartition(":")
                low = 0 if mode == "udpin" else 1  # udpin port 0: any free port
                if not host or not port.isdigit() or not low <= int(port) < 65536:
                    raise ValueError(f"endpoint {text!r}: expected {mode}:HOST:PORT with a port in {low}..65535")
                return Endpoint(mode, host.strip("[]"), int(port))  # type: ignore[arg-type]
    raise ValueError(f"endpoint {text!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")


# --- transports --------------------------------------------------------------------------------


class Transport(Protocol):
    """What :class:`MavLink` needs from a socket."""

    local_address: Address

    def send(self, data: bytes, addr: Address) -> None: ...

    def close(self) -> None: ...


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, Address], None], on_error: Callable[[Exception], None]):
        self.on_datagram = on_datagram
        self.on_error = on_error

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.on_datagram(data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable from a peer
        self.on_error(exc)


class UdpTransport:
    """A real UDP socket (asyncio datagram endpoint). Sends never block."""

    def __init__(self, transport: asyncio.DatagramTransport):
        self._t = transport
        sock = transport.get_extra_info("sockname")
        self.local_address: Address = (sock[0], sock[1])

    @classmethod
    async def open(cls, bind: Address, on_datagram: Callable[[bytes, Address], None],
                   on_error: Callable[[Exception], None]) -> "UdpTransport":
        loop = asyncio.get_running_loop()
        t, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(on_datagram, on_error), local_addr=bind)
        return cls(t)  # type: ignore[arg-type]

    def send(self, data: bytes, addr: Address) -> None:
        self._t.sendto(data, addr)

    def close(self) -> None:
        self._t.close()


class MemoryNetwork:
    """An in-process datagram network for unit tests: endpoints by fake address, delivery on
    the event loop's next turn (as a socket would), optional drop filter."""

    def __init__(self) -> None:
        self.endpoints: dict[Address, "MemoryTransport"] = {}
        self.drop: Callable[[bytes, Address, Address], bool] | None = None

    def open(self, addr: Address, on_datagram: Callable[[bytes, Address], None]) -> "MemoryTransport":
        t = MemoryTransport(self, addr, on_datagram)
        self.endpoints[addr] = t
        return t


class MemoryTransport:
    def __init__(self, net: MemoryNetwork, addr: Address, on_datagram: Callable[[bytes, Address], None]):
        self.net, self.local_address, self.on_datagram = net, addr, on_datagram
        self.closed = False

    def send(self, data: bytes, addr: Address) -> None:
        dst = self.net.endpoints.get(addr)
        if dst is None or dst.closed or (self.net.drop and self.net.drop(data, self.local_address, addr)):
            return
        asyncio.get_running_loop().call_soon(dst.on_datagram, bytes(data), self.local_address)

    def close(self) -> None:
        self.closed = True


# --- per-peer and per-component state ----------------------------------------------------------


@dataclass
class _Bucket:
    """Token bucket: ``rate`` datagrams per second, ``burst`` at most."""

    rate: float
    burst: float
    tokens: float
    t: float

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass
class PeerStats:
    """One source address: what arrived from it and what was dropped, by reason."""

    address: Address
    first_seen_s: float
    last_seen_s: float
    datagrams: int = 0
    dropped: Counter = field(default_factory=Counter)
    bucket: _Bucket | None = None


@dataclass
class ComponentLinkStats:
    """One (system, component): packets, sequence gaps (loss), rejected frames, last seen."""

    system_id: int
    component_id: int
    address: Address
    first_seen_s: float
    last_seen_s: float
    packets: int = 0
    lost: int = 0  # frames missing from the sequence numbers
    out_of_order: int = 0  # repeated or late sequence numbers
    bad_crc: int = 0  # attributed through the address this component was heard from
    rejected_signature: int = 0
    last_seq: int = -1
    conflict_address: Address | None = None
    conflict_seen_s: float = 0.0

    @property
    def loss_ratio(self) -> float:
        total = self.packets + self.lost
        return self.lost / total if total else 0.0

    def age_s(self, now: float) -> float:
        return now - self.last_seen_s


@dataclass(frozen=True)
class LinkConfig:
    """Settings of one fleet endpoint."""

    listen: Endpoint | None = None
    peers: tuple[Endpoint, ...] = ()
    system_id: int = 255
    component_id: int = MAV_COMP_ID_MISSIONPLANNER
    allowed_systems: frozenset[int] | None = None  # None: every system id heard
    max_datagrams_per_s_per_peer: float = 5000.0
    max_peers: int = 4096
    conflict_window_s: float = 2.0  # both addresses heard within this: a conflict


OWN_SYSTEM_ID = "OWN_SYSTEM_ID"  # subscribe to this pseudo-type: frames of another GCS using our system id


class _Sink:
    def write(self, b: bytes) -> None:  # pymavlink wants a file; we send ourselves
        pass


class MavLink:
    """The fleet endpoint: decode, count, route and dispatch; pack, sign and send.

    Subscribers (``subscribe``) are plain callables run on the event loop for each message of
    their types; they must not block. An exception in one is counted and logged, never raised
    into the receive path.
    """

    def __init__(self, config: LinkConfig, *, key: SigningKey | None = None, signer: Signer | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.clock = clock
        self.counters: Counter = Counter()
        self.peers: dict[Address, PeerStats] = {}
        self.components: dict[tuple[int, int], ComponentLinkStats] = {}
        self._subs: dict[str, list[Handler]] = {}
        self._subs_all: list[Handler] = []
        # raw-frame observers (the tlog): ("rx" | "tx", bytes, UNIX time s), before parsing / as sent
        self.frame_observers: list[Callable[[str, bytes, float], None]] = []
        self._transport: Transport | None = None
        self._rx = mavlink2.MAVLink(_Sink())
        self._rx.robust_parsing = True
        self._tx = mavlink2.MAVLink(_Sink(), srcSystem=config.system_id, srcComponent=config.component_id)
        self._recent_sent: deque[bytes] = deque(maxlen=64)  # to tell our echoes from another GCS with our id
        self.key = key
        self.signer = signer if signer is not None else (Signer(key) if key is not None else None)
        if self.signer is not None:
            self._tx.signing.secret_key = self.signer.key.secret
            self._tx.signing.sign_outgoing = True
            self._tx.signing.link_id = self.signer.link_id
            signer_ = self.signer
            self._verifier: Verifier | None = Verifier(self.signer.key, lambda: max(signer_.last_timestamp, timestamp_now()))
        else:
            self._verifier = None

    # --- lifecycle ---
    async def open(self, transport: Transport | None = None) -> "MavLink":
        """Open the UDP socket (or use ``transport``, e.g. a MemoryTransport's)."""
        if transport is not None:
            self._transport = transport
        else:
            bind = self.config.listen.address if self.config.listen else ("0.0.0.0", 0)
            self._transport = await UdpTransport.open(bind, self.datagram_received, self._socket_error)
        return self

    @property
    def local_address(self) -> Address:
        assert self._transport is not None, "link not open"
        return self._transport.local_address

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    @property
    def codec(self) -> Any:
        """The pymavlink codec used to build messages (``link.codec.heartbeat_encode(...)``)."""
        return self._tx

    # --- subscriptions ---
    def subscribe(self, handler: Handler, msg_types: Iterable[str] | None = None) -> Callable[[], None]:
        """Call ``handler(msg, address, t_s)`` for each message of ``msg_types`` (all if None).
        Returns a function that unsubscribes."""
        if msg_types is None:
            self._subs_all.append(handler)
            return lambda: self._subs_all.remove(handler)
        types = list(msg_types)
        for t in types:
            self._subs.setdefault(t, []).append(handler)

        def undo() -> None:
            for t in types:
                self._subs[t].remove(handler)
        return undo

    # --- receive path ---
    def _socket_error(self, exc: Exception) -> None:
        self.counters["socket_error"] += 1
        log.debug("socket error: %s", exc)

    def _peer(self, addr: Address, now: float) -> PeerStats:
        peer = self.peers.get(addr)
        if peer is None:
            if len(self.peers) >= self.config.max_peers:  # a spoofed-address flood: forget the oldest
                oldest = min(self.peers.values(), key=lambda p: p.last_seen_s)
                del self.peers[oldest.address]
                self.counters["peer_evicted"] += 1
            rate = self.config.max_datagrams_per_s_per_peer
            peer = PeerStats(addr, now, now, bucket=_Bucket(rate, rate, rate, now))
            self.peers[addr] = peer
        return peer

    def _drop(self, peer: PeerStats, reason: str) -> None:
        self.counters[reason] += 1
        peer.dropped[reason] += 1

    def datagram_received(self, data: bytes, addr: Address) -> None:
        """Feed one datagram (the transport calls this). Never raises."""
        for obs in self.frame_observers:
            obs("rx", data, time.time())
        now = self.clock()
        peer = self._peer(addr, now)
        peer.last_seen_s = now
        assert peer.bucket is not None
        if not peer.bucket.take(now):
            self._drop(peer, "flood")
            return
        peer.datagrams += 1
        self.counters["datagrams"] += 1
        rx = self._rx
        n = len(data)
        if n >= 12 and data[0] == 0xFD and not data[2] & 0xFE and n == data[1] + (25 if data[2] & 1 else 12):
            # the usual datagram: exactly one MAVLink 2 frame; decode it without the byte parser
            try:
                msgs = [rx.decode(bytearray(data))]
            except mavlink2.MAVError as e:
                msgs = [mavlink2.MAVLink_bad_data(bytearray(data), e.message)]
            except Exception as e:
                self._drop(peer, "parse_error")
                log.debug("decode error from %s: %r", addr, e)
                msgs = None
        else:
            try:
                msgs = rx.parse_buffer(data)
            except Exception as e:  # pymavlink is robust_parsing; anything else is still ours to count
                self._drop(peer, "parse_error")
                log.debug("parse error from %s: %r", addr, e)
                msgs = None
            if rx.buf_len():  # a frame cut short at the end of the datagram
                self._drop(peer, "truncated")
            rx.buf = bytearray()
            rx.buf_index = 0
            rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
        if msgs:
            for m in msgs:
                self._handle(m, addr, now, peer)

    def _handle(self, m: Message, addr: Address, now: float, peer: PeerStats) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            kind = ("bad_crc" if "CRC" in reason else "bad_prefix" if "prefix" in reason
                    else "bad_length" if "length" in reason else "bad_frame")
            self._drop(peer, kind)
            if kind == "bad_crc":
                for comp in self.components.values():
                    if comp.address == addr:
                        comp.bad_crc += 1
            return
        hdr = m._header
        sysid, compid = hdr.srcSystem, hdr.srcComponent
        if t.startswith("UNKNOWN"):
            self._drop(peer, "unknown_msg_id")
            return
        if self._verifier is not None:
            why = self._verifier.check(m._msgbuf, sysid, compid, bool(hdr.incompat_flags & MAVLINK_IFLAG_SIGNED), hdr.msgId)
            if why is not None:
                self._drop(peer, "unsigned" if why == "unsigned" else "replayed" if why.startswith("replayed")
                           else "bad_signature")
                rej = self.components.get((sysid, compid))
                if rej is not None:
                    rej.rejected_signature += 1
                return
        if sysid == self.config.system_id:
            # our own frames come back from our own address, or byte for byte as we just sent them
            if compid == self.config.component_id and (addr == self.local_address
                                                       or bytes(m.get_msgbuf()) in self._recent_sent):
                self._drop(peer, "own_echo")
                return
            self._drop(peer, "own_system_id")  # another ground station with our system id
            for h in self._subs.get(OWN_SYSTEM_ID, ()):
                self._call(h, m, addr, now)
            return
        allowed = self.config.allowed_systems
        if allowed is not None and sysid not in allowed:
            self._drop(peer, "unknown_system")
            return
        self.counters["messages"] += 1
        key = (sysid, compid)
        c = self.components.get(key)
        if c is None:
            c = self.components[key] = ComponentLinkStats(sysid, compid, addr, now, now)
        elif c.address != addr:
            if now - c.last_seen_s <= self.config.conflict_window_s:
                if c.conflict_address != addr:
                    self.counters["address_conflict"] += 1
                    log.warning("system %d component %d heard from %s and %s at once; keeping %s",
                                sysid, compid, c.address, addr, c.address)
                c.conflict_address, c.conflict_seen_s = addr, now
                # frames from the second address still count and dispatch; replies keep going
                # to the first one
            else:
                log.info("system %d component %d moved from %s to %s", sysid, compid, c.address, addr)
                c.address, c.conflict_address = addr, None
        if c.address == addr:
            c.last_seen_s = now
            seq = hdr.seq
            if c.last_seq >= 0:
                gap = (seq - c.last_seq - 1) % 256
                if gap < 128:
                    c.lost += gap
                    c.last_seq = seq
                else:
                    c.out_of_order += 1
            else:
                c.last_seq = seq
        c.packets += 1
        for h in self._subs.get(t, ()):
            self._call(h, m, addr, now)
        for h in self._subs_all:
            self._call(h, m, addr, now)

    def _call(self, h: Handler, m: Message, addr: Address, now: float) -> None:
        try:
            h(m, addr, now)
        except Exception:
            self.counters["handler_error"] += 1
            log.exception("handler %r failed on %s from %s", h, m.get_type(), addr)

    # --- send path ---
    def pack(self, msg: Message) -> bytes:
        """Frame ``msg`` (our system/component ids, next sequence number, signed if keyed)."""
        if self.signer is not None:
            self._tx.signing.timestamp = self.signer.next_timestamp()
        buf = fast_pack(msg, self._tx)  # pymavlink's own framing when signed; advances seq
        self._recent_sent.append(bytes(buf))
        return buf

    def addresses_for(self, system_id: int, component_id: int = 0) -> list[Address]:
        """Where a message for (system, component) goes: the address that component was last
        heard from; for component 0, every address of the system; unknown: the udpout peers."""
        if system_id:
            if component_id:
                c = self.components.get((system_id, component_id))
                if c is not None:
                    return [c.address]
            else:
                addrs = {c.address for (s, _), c in self.components.items() if s == system_id}
                if addrs:
                    return sorted(addrs)
            return [p.address for p in self.config.peers]
        return self.broadcast_addresses()

    def broadcast_addresses(self) -> list[Address]:
        addrs = {c.address for c in self.components.values()}
        addrs.update(p.address for p in self.config.peers)
        return sorted(addrs)

    def send(self, msg: Message, system_id: int = 0, component_id: int = 0) -> int:
        """Send to one (system, component), a whole system (component 0) or everyone (0, 0).
        Returns the number of datagrams sent (0: no route, counted as ``no_route``)."""
        if self._transport is None:
            self.counters["send_closed"] += 1
            return 0
        addrs = self.addresses_for(system_id, component_id)
        if not addrs:
            self.counters["no_route"] += 1
            return 0
        buf = self.pack(msg)
        for obs in self.frame_observers:
            obs("tx", buf, time.time())
        for a in addrs:
            try:
                self._transport.send(buf, a)
            except OSError as e:
                self.counters["send_error"] += 1
                log.debug("send to %s failed: %s", a, e)
        self.counters["sent"] += len(addrs)
        return len(addrs)
