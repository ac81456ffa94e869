"""The simulated fleet on one shared link (``fgwp-mav sim --link``): every vehicle behind one
transport, as FAPs behind one telemetry radio or a SITL fleet behind one TCP port.

Every frame that arrives on the link is heard by every vehicle (each keeps what targets it); what
any vehicle sends goes out over the one link. Without ``--link`` each vehicle has its own UDP
socket (:class:`fleet.transport.UdpTransport`); either way a vehicle talks to a transport of the
seam, never to a socket.
"""

from __future__ import annotations

from fleet.transport import Address, Receive, StateChange, Transport, TransportStats


class SharedPort:
    """One vehicle's view of the shared link (the seam's interface)."""

    def __init__(self, link: SharedLink):
        self.link = link
        self.url = link.transport.url
        self.stats = TransportStats()
        self.on_receive: Receive = lambda data, peer: None
        self.on_state: StateChange = lambda what, peer: None

    @property
    def local_address(self) -> Address:
        return self.link.transport.local_address

    async def start(self, on_receive: Receive, on_state: StateChange) -> None:
        self.on_receive, self.on_state = on_receive, on_state

    def send(self, data: bytes, peer: Address) -> None:
        self.stats.tx_frames += 1
        self.link.transport.send(data, peer)

    def default_peers(self) -> list[Address]:
        return self.link.transport.default_peers()

    def close(self) -> None:
        pass  # the link is the fleet's; it closes it once


class SharedLink:
    """One transport, fanned out to every vehicle's :class:`SharedPort`."""

    def __init__(self, transport: Transport):
        self.transport = transport
        self.ports: list[SharedPort] = []

    def port(self) -> SharedPort:
        p = SharedPort(self)
        self.ports.append(p)
        return p

    async def start(self) -> None:
        await self.transport.start(self._receive, self._state)

    def _receive(self, data: bytes, peer: Address) -> None:
        for p in self.ports:
            p.on_receive(data, peer)

    def _state(self, what: str, peer: Address) -> None:
        for p in self.ports:
            p.on_state(what, peer)

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return f"SharedLink({self.transport.url}, {len(self.ports)} vehicles)"


__all__ = ["SharedLink", "SharedPort"]
