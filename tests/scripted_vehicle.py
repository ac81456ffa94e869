"""A scripted MAVLink vehicle for the fleet tests: pymavlink codec, behaviour set per test, over any
:mod:`fleet.transport` link (real UDP by default; TCP, a pty, or an in-memory end when given one).

Each component (autopilot 1, onboard computer 191) has its own pymavlink codec, so sequence
numbers and signing are per component as on a real UAV. The test decides what it answers: param
echoes or silence, rejections, ACK sequences (IN_PROGRESS, TEMPORARILY_REJECTED, ...), packet loss
and reordering on the way out.
"""

from __future__ import annotations

import random
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from fleet.codec import new_codec
from fleet.transport import LinkUrl, Transport, UdpTransport

PX4, ARDUPILOT = mavlink2.MAV_AUTOPILOT_PX4, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA


@dataclass
class Param:
    value: float  # as sent on the wire (already encoded)
    ptype: int = 9


@dataclass
class Component:
    compid: int
    mav: Any
    mav_type: int
    autopilot: int
    params: dict[str, Param] = field(default_factory=dict)


class ScriptedVehicle:
    def __init__(
        self,
        sysid: int,
        gcs: tuple[str, int] | None,
        *,
        autopilot: int = PX4,
        key: bytes | None = None,
        port: int = 0,
        link: Transport | None = None,
    ):
        """``gcs=None``: wait to be contacted and answer whoever last sent (a udpout peer of ours).
        ``link``: the transport to speak over (default: a UDP socket on 127.0.0.1:``port``)."""
        self.port = port
        self.link: Transport = (
            link if link is not None else UdpTransport(LinkUrl("udpin", "127.0.0.1", port))
        )
        self.sysid, self.gcs = sysid, gcs
        self.components: dict[int, Component] = {}
        self.add_component(1, 2, autopilot)  # a quadrotor autopilot
        self.add_component(191, 18, 8)  # onboard controller, MAV_AUTOPILOT_INVALID
        self.base_mode, self.custom_mode = 1, 0
        self.received: list[Any] = []
        self.echo_params = True
        self.answer_reads = True
        self.reject_params: set[str] = set()
        self.command_script: dict[int, list[int]] = {}  # command -> MAV_RESULTs, one per receipt
        self.on_command: Callable[[Any], None] | None = None
        self.loss = 0.0
        self.reorder = False
        self.rng = random.Random(sysid)
        self._held: list[bytes] = []
        self.started = False
        self.key = key
        self.ts = 0
        if key:
            for c in self.components.values():
                self._sign(c.mav)

    def _sign(self, mav: Any) -> None:
        from fleet.signing import timestamp_now

        mav.signing.secret_key = self.key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp_now()

    def add_component(self, compid: int, mav_type: int, autopilot: int) -> Component:
        mav = new_codec(self.sysid, compid)
        mav.robust_parsing = True
        c = self.components[compid] = Component(compid, mav, mav_type, autopilot)
        return c

    async def start(self) -> ScriptedVehicle:
        await self.link.start(self.datagram_received, lambda what, peer: None)
        self.started = True
        return self

    @property
    def address(self) -> tuple[str, int]:
        return self.link.local_address

    def close(self) -> None:
        if self.started:
            self.link.close()
            self.started = False

    # --- sending ---
    def send(self, compid: int, msg: Any) -> None:
        c = self.components[compid]
        buf = msg.pack(c.mav)
        c.mav.seq = (c.mav.seq + 1) % 256
        self.send_raw(buf)

    def send_raw(self, buf: bytes) -> None:
        if self.gcs is None:
            peers = self.link.default_peers()  # a stream we opened: its far end
            self.gcs = peers[0] if peers else None
        if not self.started or self.gcs is None or self.rng.random() < self.loss:
            return
        if self.reorder:
            self._held.append(buf)
            if len(self._held) >= 2:
                for b in reversed(self._held):
                    self.link.send(b, self.gcs)
                self._held.clear()
            return
        self.link.send(buf, self.gcs)

    def heartbeat(self, compid: int = 1) -> None:
        c = self.components[compid]
        base, custom = (self.base_mode, self.custom_mode) if c.autopilot != 8 else (0, 0)
        self.send(compid, c.mav.heartbeat_encode(c.mav_type, c.autopilot, base, custom, 4))

    def position(self, lat: float, lon: float, alt_amsl_m: float, rel_alt_m: float = 10.0) -> None:
        mav = self.components[1].mav
        self.send(
            1,
            mav.global_position_int_encode(
                0,
                int(round(lat * 1e7)),
                int(round(lon * 1e7)),
                int(round(alt_amsl_m * 1000)),
                int(round(rel_alt_m * 1000)),
                0,
                0,
                0,
                0,
            ),
        )

    def demand(self, mbps: float, compid: int = 191) -> None:
        mav = self.components[compid].mav
        self.send(compid, mav.named_value_float_encode(0, b"DEM_MBPS", mbps))

    # --- receiving ---
    def datagram_received(self, data: bytes, addr: Any) -> None:
        if self.gcs is None:
            self.gcs = addr[:2]
        mav = self.components[1].mav
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:
            return
        mav.buf, mav.buf_index = bytearray(), 0
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            self.received.append(m)
            self._react(m)

    def _targets_me(self, m: Any) -> int | None:
        ts, tc = getattr(m, "target_system", None), getattr(m, "target_component", None)
        if ts not in (0, self.sysid):
            return None
        if tc in (0, None):
            return 1
        return tc if tc in self.components else None

    def _react(self, m: Any) -> None:
        t = m.get_type()
        comp = self._targets_me(m)
        if comp is None:
            return
        c = self.components[comp]
        if t == "PARAM_SET":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            if name not in c.params:
                return
            if name not in self.reject_params:
                c.params[name] = Param(m.param_value, m.param_type)
            if self.echo_params:
                self._param_value(c, name)
        elif t == "PARAM_REQUEST_READ":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            if name in c.params and self.answer_reads:
                self._param_value(c, name)
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            if self.on_command:
                self.on_command(m)
            script = self.command_script.get(m.command)
            result = script.pop(0) if script else 0
            if m.command == 176 and result == 0:
                self.base_mode, self.custom_mode = int(m.param1), _custom_mode(c.autopilot, m)
                self.heartbeat(1)
            self.send(
                comp,
                c.mav.command_ack_encode(
                    m.command,
                    result,
                    50 if result == 5 else 0,
                    0,
                    m.get_srcSystem(),
                    m.get_srcComponent(),
                ),
            )

    def _param_value(self, c: Component, name: str) -> None:
        p = c.params[name]
        idx = list(c.params).index(name)
        self.send(
            c.compid, c.mav.param_value_encode(name.encode(), p.value, p.ptype, len(c.params), idx)
        )


def _custom_mode(autopilot: int, m: Any) -> int:
    if autopilot == PX4:
        return (int(m.param2) & 0xFF) << 16 | (int(m.param3) & 0xFF) << 24
    return int(m.param2)


def px4_int_bits(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", v))[0]
