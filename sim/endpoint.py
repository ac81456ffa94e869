"""A simulated vehicle's MAVLink end: its codecs (autopilot and onboard computer, signed when the
fleet has a key), its transport (a port of :mod:`fleet.transport`'s seam), the link faults on
both directions, and who its telemetry goes to (the GCS addresses, or the shared link's far
ends, plus everyone who has addressed it in the last 10 s).
"""

from __future__ import annotations

import logging
import math
import random
from collections import Counter
from collections.abc import Callable
from functools import partial
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from fleet.codec import new_codec
from fleet.codec import pack as fast_pack
from fleet.signing import timestamp_now

from .context import SimContext
from .faults import FaultyPipe, LinkFaults
from .state import VehicleState

log = logging.getLogger("sim.vehicle")

AUTOPILOT = mavlink2.MAV_COMP_ID_AUTOPILOT1
ONBOARD = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER


class Endpoint:
    """Frames in and out for one vehicle; ``handle`` gets each well-formed message."""

    def __init__(
        self,
        ctx: SimContext,
        state: VehicleState,
        sysid: int,
        rng: random.Random,
        faults: LinkFaults,
        handle: Callable[[Any], None],
    ):
        self.ctx = ctx
        self.state = state
        self.fleet = state.fleet
        self.idx = state.idx
        self.sysid = sysid
        self.handle = handle
        self.codecs = {c: new_codec(sysid, c) for c in (AUTOPILOT, ONBOARD)}
        self.rx = new_codec(robust_parsing=True)
        if ctx.signing_key is not None:
            for c in self.codecs.values():
                c.signing.secret_key = ctx.signing_key
                c.signing.sign_outgoing = True
        self.transport: Any = None
        self.peers: dict[tuple[str, int], float] = {}
        # every well-formed message heard, by type, whoever it is for (the dry-run tests read it)
        self.received: Counter[str] = Counter()
        self.pipe_out = FaultyPipe(faults, rng, lambda: ctx.clock.speed)
        self.pipe_in = FaultyPipe(faults, rng, lambda: ctx.clock.speed)
        self._dests: list[tuple[str, int]] = []
        self._dests_until = -math.inf

    # --- the transport ---
    async def attach(self, transport: Any) -> None:
        """Start speaking over ``transport`` (its own UDP socket, or a port on a shared link)."""
        await transport.start(self.datagram_received, self._link_state)
        self.transport = transport

    def detach(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    def _link_state(self, what: str, peer: tuple[str, int]) -> None:
        self._dests_until = -math.inf  # a stream came or went: recompute where to send
        if what == "down":
            self.peers.pop(peer, None)

    @property
    def address(self) -> tuple[str, int]:
        return self.transport.local_address

    # --- in ---
    def datagram_received(self, data: bytes, addr: Any) -> None:
        if self.ctx.clock.now() < self.state.crashed_until:
            return
        self.pipe_in.send(data, partial(self._receive, addr=addr[:2]))

    def _receive(self, data: bytes, addr: tuple[str, int]) -> None:
        self.fleet.now_s = self.ctx.clock.now()  # between loop turns: read the clock afresh
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:
            msgs = []
        self.rx.buf, self.rx.buf_index = bytearray(), 0
        for m in msgs:
            if m.get_type() in ("BAD_DATA",) or m.get_type().startswith("UNKNOWN"):
                self.state.count("bad_in")
                continue
            self.received[m.get_type()] += 1
            if addr not in self.peers:
                self._dests_until = -math.inf  # a new peer: send to it from now on
            self.peers[addr] = self.fleet.now_s
            try:
                self.handle(m)
            except Exception:  # a sim bug must not kill the fleet; it is logged loudly
                log.exception("vehicle %d failed on %s", self.sysid, m.get_type())

    # --- out ---
    def emit(self, compid: int, msg: Any) -> None:
        fleet = self.fleet
        if fleet.now_s < fleet.crashed_until[self.idx] or self.transport is None:
            return
        c = self.codecs[compid]
        ctx = self.ctx
        if ctx.signing_key is not None:
            c.signing.timestamp = max(c.signing.timestamp + 1, timestamp_now())
        buf = fast_pack(msg, c)  # advances c.seq
        ctx.stats.messages_sent += 1
        if fleet.now_s >= self._dests_until:
            horizon = fleet.now_s - 10.0
            # one link: its far ends, not the --gcs list
            dests = (
                set(self.transport.default_peers()) if ctx.shared_link else set(ctx.gcs_addresses)
            )
            dests.update(a for a, t in self.peers.items() if t >= horizon)
            self._dests = list(dests)
            self._dests_until = fleet.now_s + 1.0
        if self.pipe_out.faults.active:
            for a in self._dests:
                self.pipe_out.send(buf, partial(self._send_late, addr=a))
        else:
            send = self.transport.send
            for a in self._dests:
                send(buf, a)

    def _send_late(self, data: bytes, addr: tuple[str, int]) -> None:
        """A delayed datagram (link faults): the socket may have closed meanwhile."""
        t = self.transport
        if t is not None:
            t.send(data, addr)
