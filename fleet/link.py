"""One asyncio MAVLink 2 endpoint for a whole fleet, over any number of links.

:mod:`fleet.codec` is the codec (pymavlink's, with fast paths: parse and pack); the links are
:mod:`fleet.transport`'s (UDP, TCP, serial,
in memory), all through the same receive and send path. Replies go to the link and address each
(system, component) was last heard on:

- a second *link* carrying the same vehicle is redundancy: the same frame arriving over both is
  processed once (a window of (sequence, CRC) per component) and the duplicate confirms that link
  as a route; when a link dies the vehicle is reached over the other at once;
- a second *address on the same link* for one (system, component) is a conflict: its frames are
  quarantined (dropped, counted in ``counters["address_conflict"]``, never applied, never
  answered) with one alarm naming both addresses, until the first address has been silent for
  ``conflict_window_s`` (the heartbeat timeout); then the vehicle is taken at its new address
  (a reboot with a new source port), with an alarm saying so.

Every frame received and sent is shown to the raw frame observers (:attr:`MavLink.raw_observers`,
e.g. a tlog writer); frames from the fleet go out unchanged to the ``forward`` endpoints (a second
ground station), and what comes back from them is routed to the fleet by target system/component.

Nothing heard over the air raises: every frame that cannot be used is dropped and counted, in
:attr:`MavLink.counters` and per peer address, with the reason.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from . import codec as mavcodec
from .codec import Message
from .listeners import notify
from .packing import pack_datagrams
from .signing import Signer, SigningKey, Verifier, timestamp_now
from .transport import (
    LinkUrl,
    StreamFramer,
    Transport,
    TransportFactory,
    TransportStats,
    UdpTransport,
    open_transport,
    parse_link_url,
)

log = logging.getLogger("fleet.link")

Address = tuple[str, int]
Handler = Callable[[Message, Address, float], None]
RawObserver = Callable[[str, bytes, str, float], None]  # ("rx" | "tx", frame bytes, link name, t_s)
Alarm = Callable[[str, str], None]  # (kind, text)

MAV_COMP_ID_MISSIONPLANNER = mavlink2.MAV_COMP_ID_MISSIONPLANNER
FORWARD_DATAGRAM_BYTES = (
    1200  # forwarded frames packed up to this (below any MTU) into one datagram
)
MAVLINK_IFLAG_SIGNED = mavcodec.IFLAG_SIGNED

# --- the read-only mode (a dry run): what may still go out to the fleet ---------------------------

# the messages a read-only link still sends: our GCS heartbeat and the read side of the parameter
# and mission protocols (a fence download ends with our MISSION_ACK); nothing here changes a vehicle
READ_ONLY_MSG_IDS = frozenset(
    {
        mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
        mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
        mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
        mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
        mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
        mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST,
        mavlink2.MAVLINK_MSG_ID_MISSION_ACK,
    }
)
# COMMAND_LONG / COMMAND_INT pass only with one of these commands (requests for a message)
READ_ONLY_COMMANDS = frozenset(
    {
        mavlink2.MAV_CMD_REQUEST_MESSAGE,
        mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        mavlink2.MAV_CMD_REQUEST_PROTOCOL_VERSION,
    }
)
_COMMAND_MSG_IDS = (mavlink2.MAVLINK_MSG_ID_COMMAND_LONG, mavlink2.MAVLINK_MSG_ID_COMMAND_INT)
_COMMAND_OFFSET = 28  # the uint16 command in both payloads (after seven 4-byte fields)


def frame_message_id(buf: bytes | bytearray) -> tuple[int, int | None]:
    """A MAVLink 1 or 2 frame's message id, and for COMMAND_LONG / COMMAND_INT its command (MAVLink
    2 trims trailing zero bytes of the payload: a missing byte reads 0); -1 when not a frame."""
    if len(buf) >= 10 and buf[0] == 0xFD:
        msg_id, payload, n = buf[7] | buf[8] << 8 | buf[9] << 16, 10, buf[1]
    elif len(buf) >= 6 and buf[0] == 0xFE:
        msg_id, payload, n = buf[5], 6, buf[1]
    else:
        return -1, None
    if msg_id not in _COMMAND_MSG_IDS:
        return msg_id, None
    body = bytes(buf[payload : payload + n]) + bytes(_COMMAND_OFFSET + 2)
    return msg_id, body[_COMMAND_OFFSET] | body[_COMMAND_OFFSET + 1] << 8


def read_only_refuses(buf: bytes | bytearray) -> str | None:
    """Why a read-only link does not send the frame ``buf`` (the message's name, with the command
    for COMMAND_LONG / COMMAND_INT), or None when it may go: a message of
    :data:`READ_ONLY_MSG_IDS`, or a command of :data:`READ_ONLY_COMMANDS`."""
    msg_id, command = frame_message_id(buf)
    if msg_id in READ_ONLY_MSG_IDS:
        return None
    if command is not None and command in READ_ONLY_COMMANDS:
        return None
    cls = mavlink2.mavlink_map.get(msg_id)
    name = cls.msgname if cls is not None else f"message id {msg_id}"
    if command is not None:
        enum = mavlink2.enums["MAV_CMD"].get(command)
        name += f" {enum.name if enum is not None else command}"
    return name


# --- endpoints and transports (fleet/transport.py) ----------------------------------------------

Endpoint = LinkUrl  # the one validated endpoint type (kept under its old name)


def parse_endpoint(text: str) -> Endpoint:
    """Parse a link URL (:func:`fleet.transport.parse_link_url`: MAVSDK's and pymavlink's forms)."""
    return parse_link_url(text)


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
class Route:
    """How one (system, component) is reached over one link."""

    address: Address
    last_seen_s: float
    trusted: bool = True  # False: a second link not yet confirmed by an identical frame


@dataclass
class ComponentLinkStats:
    """One (system, component): packets, sequence gaps (loss), rejected frames, last seen, and its
    route on each link it is heard on."""

    system_id: int
    component_id: int
    address: Address  # on the link it is reached over (see ``link``)
    first_seen_s: float
    last_seen_s: float
    packets: int = 0
    lost: int = 0  # frames missing from the sequence numbers
    out_of_order: int = 0  # repeated or late sequence numbers
    bad_crc: int = 0  # attributed through the address this component was heard from
    rejected_signature: int = 0
    duplicates: int = 0  # the same frame over a second link (or twice)
    last_seq: int = -1
    conflict_address: Address | None = None
    conflict_seen_s: float = 0.0
    link: str = ""
    routes: dict[str, Route] = field(default_factory=dict)
    recent: dict[int, tuple[int, float, str]] = field(
        default_factory=dict
    )  # seq -> (crc, t, link) accepted

    @property
    def loss_ratio(self) -> float:
        total = self.packets + self.lost
        return self.lost / total if total else 0.0

    def age_s(self, now: float) -> float:
        return now - self.last_seen_s


@dataclass(frozen=True)
class LinkConfig:
    """Settings of the fleet endpoint: its links, forwards and limits.

    ``listen``/``peers`` are the one-UDP-socket shorthand (a udpin to bind, udpout peers to send to
    from the same socket); ``links`` are further links of any kind. No link at all: one UDP socket
    on an ephemeral port."""

    listen: Endpoint | None = None
    peers: tuple[Endpoint, ...] = ()
    links: tuple[Endpoint, ...] = ()
    forward: tuple[Endpoint, ...] = ()  # every frame from the fleet goes out to these, unchanged
    forward_commands: bool = True  # False: what comes back from a forward endpoint is dropped
    # True (a dry run): every frame of ours outside READ_ONLY_MSG_IDS / READ_ONLY_COMMANDS is
    # refused at the send path and counted (``counters["read_only_refused"]``, ``refused``)
    read_only: bool = False
    system_id: int = 255
    component_id: int = MAV_COMP_ID_MISSIONPLANNER
    allowed_systems: frozenset[int] | None = None  # None: every system id heard
    max_datagrams_per_s_per_peer: float = 5000.0
    max_peers: int = 4096
    conflict_window_s: float = 2.0  # an address silent this long may be replaced by a new one
    duplicate_window_s: float = 1.0  # the same (seq, CRC) within this is one frame heard twice
    log_every_s: float = 10.0  # per-peer log lines at most this often (the rest counted)


@dataclass
class LinkInfo:
    """One link of the fleet endpoint, for the metrics."""

    name: str
    transport: Transport
    forward: bool = False
    frames: int = 0  # MAVLink frames decoded from it
    duplicates: int = 0
    up_peers: set = field(default_factory=set)

    @property
    def stats(self) -> TransportStats:
        return self.transport.stats


OWN_SYSTEM_ID = (
    "OWN_SYSTEM_ID"  # subscribe to this pseudo-type: frames of another GCS using our system id
)


class RateLimitedLog:
    """A log line per key at most every ``every_s``; the ones in between are counted and said in
    the next line ("(12 similar suppressed)")."""

    def __init__(self, logger: logging.Logger, every_s: float, clock: Callable[[], float]):
        self.logger, self.every_s, self.clock = logger, every_s, clock
        self._last: dict[Any, tuple[float, int]] = {}
        self.suppressed = 0

    def allow(self, key: Any) -> int | None:
        """None: suppress this one (counted); else go ahead, with how many were suppressed since."""
        now = self.clock()
        last = self._last.get(key)
        if last is not None and now - last[0] < self.every_s:
            self._last[key] = (last[0], last[1] + 1)
            self.suppressed += 1
            return None
        if len(self._last) > 4096:
            self._last.clear()
        self._last[key] = (now, 0)
        return last[1] if last is not None else 0

    def __call__(self, level: int, key: Any, fmt: str, *args: Any) -> None:
        n = self.allow(key)
        if n is not None:
            self.logger.log(level, fmt + (f" ({n} similar suppressed)" if n else ""), *args)


class MavLink:
    """The fleet endpoint: decode, count, route and dispatch; pack, sign and send.

    Subscribers (``subscribe``) are plain callables run on the event loop for each message of
    their types; they must not block. An exception in one is counted and logged, never raised
    into the receive path.
    """

    def __init__(
        self,
        config: LinkConfig,
        *,
        key: SigningKey | None = None,
        signer: Signer | None = None,
        clock: Callable[[], float] = time.monotonic,
        transport_factory: TransportFactory | None = None,
    ):
        self.config = config
        self.clock = clock
        self.counters: Counter = Counter()
        self.peers: dict[Address, PeerStats] = {}
        self.components: dict[tuple[int, int], ComponentLinkStats] = {}
        self.links: dict[str, LinkInfo] = {}  # fleet links then forwards, by name (the URL)
        self.raw_observers: list[RawObserver] = []
        self.refused: Counter = Counter()  # read-only mode: the frames refused, by message name
        # a recorder's taps (the tlog's fast path: no observer call, no tuple): for every datagram
        # or frame received over a link not in rx_tap_skip, rx_tap gets two appends, the link
        # clock's time (s) and then the bytes; tx_tap likewise once per frame sent to the fleet
        # (however many routes it went over). Both may be one deque: it is then in time order.
        self.rx_tap: collections.deque[float | bytes] | None = None
        self.rx_tap_skip: frozenset[str] = frozenset()
        self.tx_tap: collections.deque[float | bytes] | None = None
        self.alarm_listeners: list[Alarm] = []
        self.transport_factory = transport_factory or open_transport
        self._subs: dict[str, list[Handler]] = {}
        self._subs_all: list[Handler] = []
        self._fleet_links: list[LinkInfo] = []
        self._forwards: list[LinkInfo] = []
        self._forward_peers: dict[str, set[Address]] = {}
        # the frames accepted in this event-loop turn, forwarded at its end
        self._fwd_frames: list[bytes | bytearray] = []
        self._fwd_scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._open = False
        self._rx = mavcodec.new_codec(robust_parsing=True)
        self._fwd_rx = mavcodec.new_codec()
        self._tx = mavcodec.new_codec(config.system_id, config.component_id)
        self._recent_sent: deque[bytes] = deque(
            maxlen=64
        )  # to tell our echoes from another GCS with our id
        self._log = RateLimitedLog(log, config.log_every_s, clock)
        self.key = key
        self.signer = signer if signer is not None else (Signer(key) if key is not None else None)
        if self.signer is not None:
            mavcodec.enable_signing(self._tx, self.signer.key.secret, self.signer.link_id)
            signer_ = self.signer
            self._verifier: Verifier | None = Verifier(
                self.signer.key, lambda: max(signer_.last_timestamp, timestamp_now())
            )
        else:
            self._verifier = None

    # --- lifecycle ---
    async def open(self, transport: Transport | None = None) -> MavLink:
        """Open every configured link and forward (or only ``transport``, e.g. one end of
        :func:`fleet.transport.memory_pair`). A link that cannot be opened raises ``OSError``
        naming it; the ones already open are closed."""
        cfg = self.config
        self._loop = asyncio.get_running_loop()
        try:
            if transport is not None:
                await self._add(str(transport.url or "memory"), transport, forward=False)
            else:
                if cfg.listen is not None or cfg.peers or not cfg.links:
                    bind = cfg.listen.address if cfg.listen is not None else ("0.0.0.0", 0)
                    udp = UdpTransport(
                        cfg.listen, bind=bind, peers=tuple(p.address for p in cfg.peers)
                    )
                    await self._add(str(cfg.listen) if cfg.listen else "udp", udp, forward=False)
                for url in cfg.links:
                    await self._add(str(url), self.transport_factory(url), forward=False)
            for url in cfg.forward:
                await self._add(str(url), self.transport_factory(url), forward=True)
        except BaseException:
            self.close()
            raise
        self._open = True
        return self

    async def _add(self, name: str, t: Transport, *, forward: bool) -> None:
        while name in self.links:
            name += "'"
        info = LinkInfo(name, t, forward=forward)
        if forward:
            self._forward_peers[name] = set()
            recv = partial(self._forward_received, name=name)
        else:
            recv = partial(self._receive, link=name)
        try:
            await t.start(recv, partial(self._link_state, name))
        except OSError as e:
            raise OSError(e.errno, f"cannot open link {name}: {e.strerror or e}") from None
        self.links[name] = info
        (self._forwards if forward else self._fleet_links).append(info)

    @property
    def local_address(self) -> Address:
        """The local address of the first fleet link."""
        assert self._fleet_links, "link not open"
        return self._fleet_links[0].transport.local_address

    def close(self) -> None:
        for info in self.links.values():
            try:
                info.transport.close()
            except Exception:  # closing must go on for the others
                log.exception("closing %s", info.name)
        self.links.clear()
        self._fleet_links.clear()
        self._forwards.clear()
        self._open = False

    @property
    def codec(self) -> Any:
        """The pymavlink codec used to build messages (``link.codec.heartbeat_encode(...)``)."""
        return self._tx

    # --- subscriptions ---
    def subscribe(
        self, handler: Handler, msg_types: Iterable[str] | None = None
    ) -> Callable[[], None]:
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

    def alarm(self, kind: str, text: str, key: Any = None) -> None:
        """Tell the alarm listeners (the daemon) and log a warning; with ``key``, at most once per
        ``log_every_s`` for that key (the rest counted, and said in the next one)."""
        if key is not None:
            n = self._log.allow(key)
            if n is None:
                self.counters["alarm_suppressed"] += 1
                return
            if n:
                text += f" ({n} similar suppressed)"
        log.warning("%s", text)
        notify(self.alarm_listeners, (kind, text), self.counters, log, "alarm listener failed")

    # --- link state ---
    def _link_state(self, name: str, what: str, peer: Address) -> None:
        info = self.links.get(name)
        if info is None:
            return
        if what == "up":
            info.up_peers.add(peer)
            return
        info.up_peers.discard(peer)
        self.counters["link_down"] += 1
        moved = []
        for c in self.components.values():
            r = c.routes.get(name)
            if r is not None and r.address == peer:
                del c.routes[name]
                if c.link == name:
                    moved.append(c)
                    self._elect(c)
        if moved:
            self.alarm(
                "link_down",
                f"link {name}: {peer} lost; "
                + ", ".join(
                    f"{c.system_id}/{c.component_id} now via {c.link or 'nothing'}" for c in moved
                ),
            )

    def _elect(self, c: ComponentLinkStats) -> None:
        """Reach ``c`` over its most recently heard trusted route."""
        best = max(
            ((n, r) for n, r in c.routes.items() if r.trusted),
            key=lambda nr: nr[1].last_seen_s,
            default=None,
        )
        if best is None:
            c.link = ""
        else:
            c.link, c.address = best[0], best[1].address

    # --- receive path ---
    def _socket_error(self, exc: Exception) -> None:
        self.counters["socket_error"] += 1
        log.debug("socket error: %s", exc)

    def _peer(self, addr: Address, now: float) -> PeerStats:
        peer = self.peers.get(addr)
        if peer is None:
            if (
                len(self.peers) >= self.config.max_peers
            ):  # a spoofed-address flood: forget the oldest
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

    def datagram_received(self, data: bytes, addr: Address, link: str | None = None) -> None:
        """Feed one datagram or frame as if it came over ``link`` (default: the first). Never
        raises."""
        if link is None:
            link = self._fleet_links[0].name if self._fleet_links else "udp"
        self._receive(data, addr, link)

    def _receive(self, data: bytes, addr: Address, link: str) -> None:
        """One datagram (UDP) or frame (streams) from ``addr`` over ``link``."""
        now = self.clock()
        tap = self.rx_tap
        if tap is not None and link not in self.rx_tap_skip:
            tap.append(now)
            tap.append(data)
        if self.raw_observers:
            self._observe("rx", data, link, now)
        peer = self._peer(addr, now)
        peer.last_seen_s = now
        assert peer.bucket is not None
        if not peer.bucket.take(now):
            self._drop(peer, "flood")
            return
        peer.datagrams += 1
        self.counters["datagrams"] += 1
        rx = self._rx
        msgs: list[Message] | None
        try:
            msgs, left_over = mavcodec.decode_datagram(rx, data)
        except Exception as e:  # pymavlink is robust_parsing; anything else is still ours to count
            self._drop(peer, "parse_error")
            log.debug("parse error from %s: %r", addr, e)
            msgs = None
        else:
            if left_over:  # a frame cut short at the end of the datagram
                self._drop(peer, "truncated")
        if msgs:
            info = self.links.get(link)
            for m in msgs:
                self._handle(m, addr, now, peer, link, info)

    def _observe(self, direction: str, data: bytes, link: str, now: float) -> None:
        for fn in self.raw_observers:
            try:
                fn(direction, data, link, now)
            except Exception:
                self.counters["observer_error"] += 1
                log.exception("raw frame observer %r failed", fn)

    def _handle(
        self,
        m: Message,
        addr: Address,
        now: float,
        peer: PeerStats,
        link: str = "",
        info: LinkInfo | None = None,
    ) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            kind = (
                "bad_crc"
                if "CRC" in reason
                else "bad_prefix"
                if "prefix" in reason
                else "bad_length"
                if "length" in reason
                else "bad_frame"
            )
            self._drop(peer, kind)
            if kind == "bad_crc":
                for comp in self.components.values():
                    if comp.address == addr:
                        comp.bad_crc += 1
            return
        hdr, crc, msgbuf = mavcodec.frame_of(m)
        sysid, compid = hdr.srcSystem, hdr.srcComponent
        if t.startswith("UNKNOWN"):
            self._drop(peer, "unknown_msg_id")
            return
        key = (sysid, compid)
        c = self.components.get(key)
        seq = hdr.seq
        if c is not None:
            prev = c.recent.get(seq)
            if (
                prev is not None
                and prev[0] == crc
                and prev[2] != link
                and now - prev[1] <= self.config.duplicate_window_s
            ):
                # the same frame over a second link (on the same link it is a replay: see below)
                self._duplicate(c, link, addr, now, peer, info)
                return
        if self._verifier is not None:
            why = self._verifier.check(
                msgbuf, sysid, compid, bool(hdr.incompat_flags & MAVLINK_IFLAG_SIGNED), hdr.msgId
            )
            if why is not None:
                self._drop(
                    peer,
                    "unsigned"
                    if why == "unsigned"
                    else "replayed"
                    if why.startswith("replayed")
                    else "bad_signature",
                )
                if c is not None:
                    c.rejected_signature += 1
                return
        if sysid == self.config.system_id:
            # our own frames come back from our own address, or byte for byte as we just sent them
            if compid == self.config.component_id and (
                addr == self.local_address or bytes(m.get_msgbuf()) in self._recent_sent
            ):
                self._drop(peer, "own_echo")
                return
            self._drop(peer, "own_system_id")  # another ground station with our system id
            for h in self._subs.get(OWN_SYSTEM_ID, ()):
                self._call(h, m, addr, now)
            return
        allowed = self.config.allowed_systems
        if allowed is not None and sysid not in allowed:
            self._drop(peer, "unknown_system")
            self._log(
                logging.WARNING,
                ("unknown_system", sysid),
                "%s from system %d at %s:%s over %s dropped: system %d is not in the fleet's "
                "configuration (gateway, access_points); %d such frames so far",
                t,
                sysid,
                addr[0],
                addr[1],
                link,
                sysid,
                self.counters["unknown_system"],
            )
            return
        if c is None:
            c = self.components[key] = ComponentLinkStats(sysid, compid, addr, now, now, link=link)
            c.routes[link] = Route(addr, now)
        else:
            r = c.routes.get(link)
            if r is None or r.address != addr or not r.trusted:
                if not self._admit(c, r, link, addr, now, peer):
                    return
            else:
                r.last_seen_s = now
            if c.link != link and (not c.link or c.routes[c.link].last_seen_s < now - 0.5):
                self._elect(c)  # the route in use fell quiet: reach it over the one just heard
        c.last_seen_s = now
        recent = c.recent
        recent[seq] = (crc, now, link)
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
        self.counters["messages"] += 1
        if info is not None:
            info.frames += 1
        if self._forwards:  # forwarded at the end of the loop turn (_flush_forward)
            self._fwd_frames.append(msgbuf)
            if not self._fwd_scheduled and self._loop is not None:
                self._fwd_scheduled = True
                self._loop.call_soon(self._flush_forward)
        for h in self._subs.get(t, ()):
            self._call(h, m, addr, now)
        for h in self._subs_all:
            self._call(h, m, addr, now)

    def _fresh(self, r: Route | None, now: float) -> bool:
        return r is not None and r.trusted and now - r.last_seen_s <= self.config.conflict_window_s

    def _admit(
        self,
        c: ComponentLinkStats,
        r: Route | None,
        link: str,
        addr: Address,
        now: float,
        peer: PeerStats,
    ) -> bool:
        """A frame from a route not (yet) trusted: a conflicting address on the same link is
        quarantined; a new link is trusted once an identical frame confirmed it, or once the
        vehicle is heard nowhere else."""
        if r is not None and r.trusted and r.address != addr:
            if self._fresh(r, now):
                self._quarantine(c, r, link, addr, now, peer)
                return False
            old = r.address
            r.address, r.last_seen_s = addr, now
            c.conflict_address = None
            if c.link == link:
                c.address = addr
            self.counters["moved"] += 1
            self.alarm(
                "moved",
                f"system {c.system_id} component {c.component_id} moved from {old} to {addr} on "
                f"{link} (the old address silent for {self.config.conflict_window_s:.1f} s)",
                key=("moved", c.system_id, c.component_id),
            )
            return True
        elsewhere = any(self._fresh(o, now) for n, o in c.routes.items() if n != link)
        if elsewhere:  # heard on another link right now: this one must first carry the same frames
            c.routes[link] = Route(addr, now, trusted=False)
            self._drop(peer, "unconfirmed_link")
            return False
        c.routes[link] = Route(addr, now)
        if c.link != link:
            self._elect(c)
        return True

    def _quarantine(
        self, c: ComponentLinkStats, r: Route, link: str, addr: Address, now: float, peer: PeerStats
    ) -> None:
        """A frame for ``c`` from a second address on the same link while the first is heard."""
        self._drop(peer, "address_conflict")
        if (
            c.conflict_address != addr
        ):  # a new pair: one alarm (rate-limited per component: a port sweep)
            self.alarm(
                "address_conflict",
                f"system {c.system_id} component {c.component_id} heard from {r.address} and "
                f"{addr} at once on {link}; frames from {addr} quarantined",
                key=("conflict-alarm", c.system_id, c.component_id),
            )
        else:
            self._log(
                logging.INFO,
                ("conflict", c.system_id, c.component_id),
                "system %d component %d: still heard from %s besides %s on %s (quarantined)",
                c.system_id,
                c.component_id,
                addr,
                r.address,
                link,
            )
        c.conflict_address, c.conflict_seen_s = addr, now

    def _duplicate(
        self,
        c: ComponentLinkStats,
        link: str,
        addr: Address,
        now: float,
        peer: PeerStats,
        info: LinkInfo | None,
    ) -> None:
        """The same frame again (over a second link): counted, dropped, and it confirms the
        route."""
        r = c.routes.get(link)
        if r is not None and r.address != addr and self._fresh(r, now):
            self._quarantine(
                c, r, link, addr, now, peer
            )  # a copy from a second address: still a conflict
            return
        self._drop(peer, "duplicate")
        c.duplicates += 1
        if info is not None:
            info.duplicates += 1
        if r is None or not r.trusted:
            c.routes[link] = Route(addr, now)
        elif r.address == addr:
            r.last_seen_s = now

    def _call(self, h: Handler, m: Message, addr: Address, now: float) -> None:
        try:
            h(m, addr, now)
        except Exception:
            self.counters["handler_error"] += 1
            log.exception("handler %r failed on %s from %s", h, m.get_type(), addr)

    # --- forwarding (a second ground station beside us) ---
    def _flush_forward(self) -> None:
        """Send the frames accepted during this event-loop turn to every forward endpoint:
        unchanged, in order, packed several to a datagram (up to :data:`FORWARD_DATAGRAM_BYTES`,
        :func:`fleet.packing.pack_datagrams`): one send per burst instead of per frame; every
        MAVLink reader parses such datagrams."""
        self._fwd_scheduled = False
        frames = self._fwd_frames
        if not frames:
            return
        self._fwd_frames = []
        datagrams = pack_datagrams(frames, FORWARD_DATAGRAM_BYTES)
        now = self.clock()
        for info in self._forwards:
            t = info.transport
            peers = t.default_peers() or self._forward_peers[info.name]
            for data in datagrams:
                for p in peers:
                    t.send(data, p)
                if self.raw_observers:
                    self._observe("tx", data, info.name, now)

    def _forward_received(self, data: bytes, addr: Address, name: str) -> None:
        """Frames from a forward endpoint: to the fleet by target system/component (broadcast:
        everyone), or dropped and counted when ``forward_commands`` is off."""
        self._forward_peers[name].add(addr)
        if len(self._forward_peers[name]) > 64:
            self._forward_peers[name] = {addr}
        now = self.clock()
        if self.raw_observers:
            self._observe("rx", data, name, now)
        frames = StreamFramer().feed(data)
        for frame in frames:
            if not self.config.forward_commands:
                self.counters["forward_dropped"] += 1
                continue
            try:
                m = self._fwd_rx.decode(bytearray(frame))
            except Exception:
                self.counters["forward_bad_frame"] += 1
                continue
            target_sys = int(getattr(m, "target_system", 0) or 0)
            target_comp = int(getattr(m, "target_component", 0) or 0)
            routes = self.routes_for(target_sys, target_comp)
            if not routes:
                self.counters["forward_no_route"] += 1
                continue
            self.counters["forwarded_in"] += 1
            self._send_raw(frame, routes, now, forwarded=True)

    # --- send path ---
    def pack(self, msg: Message) -> bytes:
        """Frame ``msg`` (our system/component ids, next sequence number, signed if keyed)."""
        if self.signer is not None:
            mavcodec.set_signing_timestamp(self._tx, self.signer.next_timestamp())
        buf = mavcodec.pack(msg, self._tx)  # pymavlink's own framing when signed; advances seq
        self._recent_sent.append(bytes(buf))
        return buf

    def _default_routes(self) -> list[tuple[str, Address]]:
        return [(i.name, a) for i in self._fleet_links for a in i.transport.default_peers()]

    def routes_for(self, system_id: int, component_id: int = 0) -> list[tuple[str, Address]]:
        """Where a message for (system, component) goes, as (link, address): the route that
        component was last heard on; for component 0, every component's of the system; for
        system 0, every known route and every link's default peers; unknown: the default peers
        (udpout peers, connected streams)."""
        comps = self.components
        if system_id:
            if component_id:
                c = comps.get((system_id, component_id))
                if c is not None and c.link:
                    return [(c.link, c.address)]
            else:
                routes = {
                    (c.link, c.address) for (s, _), c in comps.items() if s == system_id and c.link
                }
                if routes:
                    return sorted(routes)
            return self._default_routes()
        routes = {(c.link, c.address) for c in comps.values() if c.link}
        routes.update(self._default_routes())
        return sorted(routes)

    def addresses_for(self, system_id: int, component_id: int = 0) -> list[Address]:
        """The addresses of :meth:`routes_for`."""
        return [a for _, a in self.routes_for(system_id, component_id)]

    def broadcast_addresses(self) -> list[Address]:
        return self.addresses_for(0, 0)

    def _send_raw(
        self,
        buf: bytes,
        routes: list[tuple[str, Address]],
        now: float,
        *,
        forwarded: bool = False,
    ) -> int:
        """The one way a frame goes out to the fleet (``send``, ``send_param_sets``, forwarded
        frames). A read-only link refuses every frame of ours that could change a vehicle
        (:func:`read_only_refuses`; counted, logged, 0 sent); frames forwarded from a second ground
        station are the operator's own (``forward_commands`` decides about those)."""
        if self.config.read_only and not forwarded:
            why = read_only_refuses(buf)
            if why is not None:
                self.counters["read_only_refused"] += 1
                self.refused[why] += 1
                self._log(
                    logging.WARNING,
                    ("read_only", why),
                    "read-only link (dry run): %s not sent",
                    why,
                )
                return 0
        sent = 0
        tap = self.tx_tap
        for name, a in routes:
            info = self.links.get(name)
            if info is None:
                self.counters["send_closed"] += 1
                continue
            if tap is not None:  # one record however many routes the frame goes over
                tap.append(now)
                tap.append(buf)
                tap = None
            try:
                info.transport.send(buf, a)
                sent += 1
            except OSError as e:
                self.counters["send_error"] += 1
                self._log(
                    logging.DEBUG, ("send", name), "send to %s over %s failed: %s", a, name, e
                )
            if self.raw_observers:
                self._observe("tx", buf, name, now)
        return sent

    def send(self, msg: Message, system_id: int = 0, component_id: int = 0) -> int:
        """Send to one (system, component), a whole system (component 0) or everyone (0, 0).
        Returns the number of frames sent (0: no route, counted as ``no_route``)."""
        if not self._open:
            self.counters["send_closed"] += 1
            return 0
        routes = self.routes_for(system_id, component_id)
        if not routes:
            self.counters["no_route"] += 1
            return 0
        n = self._send_raw(self.pack(msg), routes, self.clock())
        self.counters["sent"] += n
        return n

    def send_param_sets(
        self, targets: Sequence[tuple[int, int]], param_id: bytes, value: float, param_type: int
    ) -> list[int]:
        """PARAM_SET(``param_id``, ``value``, ``param_type``) to each (system, component) of
        ``targets``, framed at once by :func:`fleet.codec.pack_param_sets` (the frames :meth:`send`
        would make one after the other, signed when keyed). The frames sent per target, counted
        as :meth:`send` counts them (a target without a route gets no frame and no sequence
        number)."""
        if not self._open:
            self.counters["send_closed"] += len(targets)
            return [0] * len(targets)
        comps, default = self.components, None
        routes = []
        for s, c in targets:  # routes_for, with the default routes looked up once
            k = comps.get((s, c)) if s and c else None
            if k is not None and k.link:
                routes.append([(k.link, k.address)])
            elif s and c:
                if default is None:
                    default = self._default_routes()
                routes.append(default)
            else:
                routes.append(self.routes_for(s, c))
        routed = [t for t, r in zip(targets, routes, strict=True) if r]
        frames = mavcodec.pack_param_sets(
            self._tx,
            routed,
            param_id,
            value,
            param_type,
            self.signer.next_timestamp if self.signer is not None else None,
        )
        self._recent_sent.extend(frames[-self._recent_sent.maxlen :])  # type: ignore[operator]
        now, out, it = self.clock(), [], iter(frames)
        send = self._send_raw
        for r in routes:
            out.append(send(next(it), r, now) if r else 0)
        if len(frames) < len(routes):
            self.counters["no_route"] += len(routes) - len(frames)
        if frames:
            self.counters["sent"] += sum(out)
        return out
