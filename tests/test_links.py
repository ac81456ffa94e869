"""Field links (issue 14 part 1) and identity quarantine (issue 12 part 1): URLs, the stream
framing, several links at once with duplicates and failover, TCP both ways with a reconnect, a
serial line (a pty pair) with all FAPs on it beside the FGW on UDP, and the quarantine of a second
address, a changed flavour and two autopilot uids for one system id."""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty

import pytest
from aio import run, until
from helpers import ORIGIN, cli
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError
from scripted_vehicle import ARDUPILOT, PX4, Param, ScriptedVehicle, mavlink2

from fgwp_mav.service.config import ConfigError, load_config
from fgwp_mav.service.daemon import fleet_config
from fleet.commands import CommandStatus
from fleet.fleet import Fleet, FleetConfig
from fleet.frames import GeoPoint
from fleet.link import LinkConfig
from fleet.link_metrics import link_metrics_lines
from fleet.modes import Flavour
from fleet.params import ParamStatus
from fleet.transport import (
    LinkUrl,
    LinkUrlField,
    StreamFramer,
    TcpClientTransport,
    TcpServerTransport,
    UdpTransport,
    memory_pair,
    parse_link_url,
)

PX4_POSCTL = 3 << 16
PX4_OFFBOARD = 6 << 16


# --- URLs --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        ("udpin://0.0.0.0:14550", LinkUrl("udpin", "0.0.0.0", 14550)),
        ("udpout://127.0.0.1:14551", LinkUrl("udpout", "127.0.0.1", 14551)),
        ("tcpin://127.0.0.1:5760", LinkUrl("tcpin", "127.0.0.1", 5760)),
        ("tcpout://127.0.0.1:5760", LinkUrl("tcpout", "127.0.0.1", 5760)),
        ("serial:///dev/ttyUSB0:57600", LinkUrl("serial", device="/dev/ttyUSB0", baud=57600)),
        ("udpin:0.0.0.0:14550", LinkUrl("udpin", "0.0.0.0", 14550)),
        ("udp:0.0.0.0:14550", LinkUrl("udpin", "0.0.0.0", 14550)),
        ("udpout:10.0.0.2:14550", LinkUrl("udpout", "10.0.0.2", 14550)),
        ("tcp:127.0.0.1:5760", LinkUrl("tcpout", "127.0.0.1", 5760)),
        ("tcpin:0.0.0.0:5760", LinkUrl("tcpin", "0.0.0.0", 5760)),
        ("/dev/ttyUSB0,57600", LinkUrl("serial", device="/dev/ttyUSB0", baud=57600)),
        ("serial:/dev/ttyACM0:115200", LinkUrl("serial", device="/dev/ttyACM0", baud=115200)),
    ],
)
def test_link_urls_in_mavsdk_and_pymavlink_forms_give_one_type(text, expected):
    url = parse_link_url(text)
    assert url == expected
    assert parse_link_url(str(url)) == url  # the canonical (MAVSDK) form parses back


@pytest.mark.parametrize(
    "text, words",
    [
        ("serial:///dev/ttyUSB0", "baud rate is required"),
        ("/dev/ttyUSB0", "baud rate is required"),
        ("serial:///dev/ttyUSB0:12345", "not a serial rate"),
        ("tcpout://127.0.0.1:0", "port in 1..65535"),
        ("udpout://host", "HOST:PORT"),
        ("http://x:1", "unknown scheme"),
        ("nonsense", "expected udpin://"),
    ],
)
def test_bad_link_urls_are_refused_naming_the_text(text, words):
    with pytest.raises(ValueError) as e:
        parse_link_url(text)
    assert words in str(e.value) and repr(text) in str(e.value)


def test_link_url_is_a_pydantic_field_type():
    class M(BaseModel):
        links: list[LinkUrlField]

    m = M.model_validate({"links": ["tcp:127.0.0.1:5760", "/dev/ttyUSB0,57600"]})
    assert m.links[0].mode == "tcpout" and m.links[1].baud == 57600
    assert m.model_dump()["links"] == ["tcpout://127.0.0.1:5760", "serial:///dev/ttyUSB0:57600"]
    with pytest.raises(ValidationError):
        M.model_validate({"links": ["serial:///dev/ttyUSB0"]})


def test_a_bad_link_in_the_config_names_the_key_and_where_it_came_from(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[mavlink]\nlinks = ["udpin://127.0.0.1:14550", "serial:///dev/ttyUSB0"]\n')
    with pytest.raises(ConfigError) as e:
        load_config(p, environ={})
    msg = str(e.value)
    assert (
        msg.startswith(f"{p}: mavlink.links.1:")
        and "baud rate is required" in msg
        and "\n" not in msg
    )
    p.write_text('[mavlink]\nlinks = ["tcpout://127.0.0.1:5760"]\n')
    assert load_config(p, environ={}).mavlink.links == [LinkUrl("tcpout", "127.0.0.1", 5760)]
    with pytest.raises(ConfigError) as e:
        load_config(p, environ={"FGWP_MAVLINK__LINKS": '["tcpout://127.0.0.1:99999"]'})
    assert str(e.value).startswith("environment variable FGWP_MAVLINK__LINKS: mavlink.links.0:")
    with pytest.raises(ConfigError) as e:
        load_config(p, environ={"FGWP_MAVLINK__FORWARD": '["qgc"]'})
    assert "FGWP_MAVLINK__FORWARD" in str(e.value) and "mavlink.forward.0" in str(e.value)


def test_the_service_config_builds_every_link_and_forward(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(
        '[mavlink]\nlisten = "tcp:127.0.0.1:5760"\nlinks = ["/dev/ttyUSB0,57600"]\n'
        'forward = ["udpout://127.0.0.1:14551"]\nforward_commands = false\n'
    )
    link = fleet_config(load_config(p, environ={})).link
    assert link.listen is None  # a non-UDP listen is the one-link shorthand of links
    assert [str(u) for u in link.links] == [
        "tcpout://127.0.0.1:5760",
        "serial:///dev/ttyUSB0:57600",
    ]
    assert [str(u) for u in link.forward] == [
        "udpout://127.0.0.1:14551"
    ] and not link.forward_commands
    p.write_text('[mavlink]\nlisten = "udpin:127.0.0.1:14550"\n')
    link = fleet_config(load_config(p, environ={})).link
    assert (
        str(link.listen) == "udpin://127.0.0.1:14550" and link.links == () and link.forward_commands
    )


# --- stream framing ----------------------------------------------------------------------------


def _frames(n: int, signed_every: int = 0) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    out = []
    for i in range(n):
        if i % 3 == 0:
            msg = mav.heartbeat_encode(2, 12, 1, i, 4)
        elif i % 3 == 1:
            msg = mav.global_position_int_encode(
                i, 411687000 + i, -86790000, 100000, 10000, 0, 0, 0, 0
            )
        else:
            msg = mav.named_value_float_encode(i, b"DEM_MBPS", float(i))
        out.append(bytes(msg.pack(mav)))
    return out


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.integers(0, 10_000), max_size=12),
    st.lists(st.binary(max_size=12), min_size=5, max_size=5),
)
def test_stream_framing_finds_every_frame_whatever_the_cuts_and_noise(cuts, noise):
    frames = _frames(5)
    # noise between frames (it may hold start markers); no byte of noise may swallow a frame
    stream = b"".join(
        noise[i].replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x01") + f
        for i, f in enumerate(frames)
    )
    # leading noise as it is, start markers and all; a false start claiming a long frame holds the
    # frames after it back until enough bytes arrived to check its CRC: the trailing zeros
    stream = noise[0] + stream + bytes(300)
    pieces, last = [], 0
    for c in sorted(set(x % (len(stream) + 1) for x in cuts)):
        pieces.append(stream[last:c])
        last = c
    pieces.append(stream[last:])
    fr = StreamFramer()
    got = [f for p in pieces for f in fr.feed(p)]
    assert got == frames


def test_stream_framing_split_at_every_byte_boundary():
    frames = _frames(4)
    stream = b"\x00\xfd\x07junk" + b"".join(frames)
    for cut in range(len(stream) + 1):
        fr = StreamFramer()
        got = fr.feed(stream[:cut]) + fr.feed(stream[cut:])
        assert got == frames, cut
    fr = StreamFramer()  # one byte at a time
    assert [f for b in stream for f in fr.feed(bytes([b]))] == frames
    assert fr.skipped_bytes == 7


# --- several links: duplicates, failover (in memory) ---------------------------------------------


class Tee:
    """A vehicle's side of several links: what it sends goes out on all of them (redundancy)."""

    def __init__(self, *ends):
        self.ends = list(ends)
        self.local_address = ends[0].local_address
        self.url = None

    async def start(self, on_receive, on_state):
        for e in self.ends:
            await e.start(on_receive, on_state)

    def send(self, data, peer):
        for e in self.ends:
            for p in e.default_peers():
                e.send(data, p)

    def default_peers(self):
        return [("tee", 0)]

    def close(self):
        for e in self.ends:
            e.close()


def memory_fleet_config(n_links: int, **kw) -> tuple[FleetConfig, list]:
    """A fleet on ``n_links`` in-memory links; returns the vehicle-side ends."""
    pairs = [memory_pair(("fleet", i), ("vehicle", i)) for i in range(n_links)]
    urls = tuple(LinkUrl("udpin", "mem", i + 1) for i in range(n_links))
    ends = {u: p[0] for u, p in zip(urls, pairs, strict=True)}
    return (
        FleetConfig(
            link=LinkConfig(links=urls), origin=ORIGIN, transport_factory=ends.__getitem__, **kw
        ),
        [p[1] for p in pairs],
    )


async def _ready(fleet, vs, need=(1, 191)):
    for v in vs:
        for c in need:
            v.heartbeat(c)
    assert await until(
        lambda: all(
            fleet.registry.vehicle(v.sysid) is not None
            and set(need) <= set(fleet.registry.vehicle(v.sysid).components)
            for v in vs
        )
    )


def test_the_same_frame_over_two_links_is_processed_once_and_a_dead_link_fails_over():
    async def main():
        cfg, (end_a, end_b) = memory_fleet_config(2)
        async with Fleet.open(cfg) as fleet:
            v = await ScriptedVehicle(2, ("tee", 0), link=Tee(end_a, end_b)).start()
            v.components[191].params["WIFI_TXPWR"] = Param(0.0)
            seen = []
            fleet.link.subscribe(lambda m, a, t: seen.append(m.get_seq()), ("NAMED_VALUE_FLOAT",))
            await _ready(fleet, [v])
            for i in range(20):
                v.demand(float(i))
            assert await until(lambda: len(seen) >= 20)
            await asyncio.sleep(0.05)
            assert len(seen) == 20  # each frame once though it came twice
            c = fleet.link.components[(2, 191)]
            assert c.duplicates >= 20 and fleet.link.counters["duplicate"] >= 20
            assert c.lost == 0 and c.out_of_order == 0  # the merged stream has no gaps
            assert all(r.trusted for r in c.routes.values()) and len(c.routes) == 2
            infos = list(fleet.link.links.values())
            assert sum(i.frames for i in infos) == fleet.link.counters["messages"]
            assert (await fleet.params.set(2, 191, "WIFI_TXPWR", 5.0)).ok
            text = "\n".join(link_metrics_lines(fleet.link))
            for name in ("udpin://mem:1", "udpin://mem:2"):
                assert f'fgwp_link_frames_total{{link="{name}",role="fleet"}}' in text
            dups = [
                int(x.rsplit(" ", 1)[1])
                for x in text.splitlines()
                if x.startswith("fgwp_link_duplicates_total{")
            ]
            assert sum(dups) == c.duplicates + sum(
                o.duplicates for k, o in fleet.link.components.items() if k != (2, 191)
            )
            used = c.link
            dead = end_a if used.endswith(":1") else end_b
            alarms = []
            fleet.on_alarm(lambda kind, text: alarms.append((kind, text)))
            dead.kill()  # the link in use dies mid-flight
            assert c.link and c.link != used  # failed over at once
            assert any(k == "link_down" for k, _ in alarms)
            r = await fleet.params.set(2, 191, "WIFI_TXPWR", 7.0)
            assert r.ok and v.components[191].params["WIFI_TXPWR"].value == 7.0
            v.close()

    run(main())


def test_a_second_link_is_not_trusted_until_it_carries_the_same_frames():
    async def main():
        cfg, (end_a, end_b) = memory_fleet_config(2)
        async with Fleet.open(cfg) as fleet:
            v = await ScriptedVehicle(2, ("fleet", 0), link=end_a).start()
            await _ready(fleet, [v])
            intruder = await ScriptedVehicle(
                2, ("fleet", 1), link=end_b
            ).start()  # same ids, other link
            intruder.custom_mode = PX4_POSCTL
            for _ in range(5):
                intruder.heartbeat(1)
            assert await until(lambda: fleet.link.counters["unconfirmed_link"] == 5)
            assert fleet.registry.vehicle(2).mode != "POSCTL"
            assert fleet.link.components[(2, 1)].link.endswith(":1")  # still reached over the first

    run(main())


# --- quarantine of a second address on the same link (issue 12 part 1) ---------------------------


def udp_config(**kw) -> FleetConfig:
    return FleetConfig(
        link=LinkConfig(listen=parse_link_url("udpin://127.0.0.1:0")), origin=ORIGIN, **kw
    )


def test_spoofed_heartbeats_from_a_second_port_are_quarantined_and_never_answered():
    async def main():
        async with Fleet.open(udp_config()) as fleet:
            alarms = []
            fleet.on_alarm(lambda kind, text: alarms.append((kind, text)))
            v = await ScriptedVehicle(1, fleet.link.local_address).start()
            spoof = await ScriptedVehicle(1, fleet.link.local_address).start()
            try:
                v.custom_mode = PX4_OFFBOARD
                await _ready(fleet, [v], need=(1,))
                spoof.custom_mode = PX4_POSCTL
                for i in range(30):
                    spoof.heartbeat(1)
                    if i % 10 == 0:
                        v.heartbeat(1)
                    await asyncio.sleep(0.002)
                assert await until(lambda: fleet.link.counters["address_conflict"] == 30)
                assert fleet.registry.vehicle(1).mode == "OFFBOARD"  # never applied
                conflicts = [t for k, t in alarms if k == "address_conflict"]
                assert (
                    len(conflicts) == 1
                    and str(v.address) in conflicts[0]
                    and str(spoof.address) in conflicts[0]
                )
                assert fleet.link.peers[spoof.address].dropped["address_conflict"] == 30
                # never answered: our heartbeats and replies go to the first address only
                n0 = len(v.received)
                assert await until(lambda: len(v.received) >= n0 + 2, 4.0)
                assert spoof.received == []
                assert fleet.link.addresses_for(1, 1) == [v.address]
            finally:
                v.close()
                spoof.close()

    run(main())


def test_the_flavour_is_fixed_by_the_first_heartbeat():
    async def main():
        async with Fleet.open(udp_config()) as fleet:
            alarms = []
            fleet.on_alarm(lambda kind, text: alarms.append(kind))
            v = await ScriptedVehicle(1, fleet.link.local_address, autopilot=PX4).start()
            try:
                await _ready(fleet, [v], need=(1,))
                v.components[1].autopilot = ARDUPILOT  # the same address now claims ArduPilot
                for _ in range(3):
                    v.heartbeat(1)
                assert await until(lambda: fleet.registry.counters["flavour_change"] == 3)
                assert fleet.registry.vehicle(1).flavour is Flavour.PX4
                assert alarms.count("flavour_change") == 1
            finally:
                v.close()

    run(main())


def test_a_vehicle_rebooted_with_a_new_port_is_taken_after_the_heartbeat_timeout():
    async def main():
        async with Fleet.open(udp_config(heartbeat_timeout_s=0.6)) as fleet:
            alarms = []
            fleet.on_alarm(lambda kind, text: alarms.append((kind, text)))
            old = await ScriptedVehicle(1, fleet.link.local_address).start()
            await _ready(fleet, [old], need=(1,))
            old.close()  # rebooted: the old socket is gone
            new = await ScriptedVehicle(1, fleet.link.local_address).start()
            try:
                new.heartbeat(1)  # at once: the old address was heard a moment ago
                assert await until(lambda: fleet.link.counters["address_conflict"] == 1)
                assert fleet.link.addresses_for(1, 1) == [old.address]

                async def beat():
                    while True:
                        new.heartbeat(1)
                        await asyncio.sleep(0.1)

                task = asyncio.create_task(beat())
                try:
                    assert await until(lambda: fleet.link.addresses_for(1, 1) == [new.address], 3.0)
                finally:
                    task.cancel()
                assert any(k == "moved" and str(new.address) in t for k, t in alarms)
                assert fleet.link.counters["moved"] == 1
                assert 'fgwp_link_events_total{event="moved"} 1' in link_metrics_lines(fleet.link)
            finally:
                new.close()

    run(main())


def test_two_autopilot_uids_for_one_system_id_refuse_every_command():
    async def main():
        cfg, (end,) = memory_fleet_config(1)
        async with Fleet.open(cfg) as fleet:
            alarms = []
            fleet.on_alarm(lambda kind, text: alarms.append(text))
            v = await ScriptedVehicle(
                3, ("fleet", 0), link=end
            ).start()  # e.g. two FAPs behind one radio
            v.components[191].params["WIFI_TXPWR"] = Param(0.0)
            await _ready(fleet, [v])
            assert (await fleet.params.set(3, 191, "WIFI_TXPWR", 2.0)).ok
            mav = v.components[1].mav

            def version(uid):
                return mav.autopilot_version_encode(
                    0, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid
                )

            v.send(1, version(0xA1))
            v.send(1, version(0xB2))
            assert await until(lambda: fleet.registry.identity_conflict(3) is not None)
            assert len(alarms) == 1 and "0xa1" in alarms[0] and "0xb2" in alarms[0]
            r = await fleet.params.set(3, 191, "WIFI_TXPWR", 9.0)
            assert r.status is ParamStatus.REFUSED and "0xa1" in r.detail
            assert v.components[191].params["WIFI_TXPWR"].value == 2.0
            c = await fleet.commands.command_long(3, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1])
            assert c.status is CommandStatus.REFUSED
            fleet.offboard.set_target(3, GeoPoint(41.1687, -8.6790, 110.0))
            assert await until(lambda: fleet.offboard.counters["refused"] >= 2)
            assert not any(m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT" for m in v.received)
            hold = await fleet.offboard.hold(3)
            assert not hold.ok and "two vehicles claim" in hold.detail
            fleet.offboard.stop(3)
            fleet.registry.resolve_identity(3, 0xA1)
            assert (await fleet.params.set(3, 191, "WIFI_TXPWR", 9.0)).ok

    run(main())


# --- TCP both ways, with a reconnect -----------------------------------------------------------


def test_tcp_server_link_serves_clients_and_takes_a_reconnected_vehicle_at_once():
    async def main():
        cfg = FleetConfig(
            link=LinkConfig(links=(parse_link_url("tcpin://127.0.0.1:0"),)), origin=ORIGIN
        )
        async with Fleet.open(cfg) as fleet:
            port = fleet.link.local_address[1]
            url = LinkUrl("tcpout", "127.0.0.1", port)
            v = await ScriptedVehicle(2, url.address, link=TcpClientTransport(url)).start()
            v.components[191].params["WIFI_TXPWR"] = Param(0.0)
            await _ready(fleet, [v])
            assert (await fleet.params.set(2, 191, "WIFI_TXPWR", 4.0)).ok
            first = fleet.link.components[(2, 1)].address
            v.close()  # the TCP connection is reset; the vehicle comes back on a new one
            v2 = await ScriptedVehicle(2, url.address, link=TcpClientTransport(url)).start()
            try:
                v2.components[191].params["WIFI_TXPWR"] = Param(4.0)
                await until(lambda: fleet.link.counters["link_down"] >= 1)
                await _ready(fleet, [v2])
                c = fleet.link.components[(2, 1)]
                assert await until(lambda: c.link != "" and c.address != first)
                assert (
                    fleet.link.counters["address_conflict"] == 0
                )  # the old stream is gone: no conflict
                assert (await fleet.params.set(2, 191, "WIFI_TXPWR", 6.0)).ok
            finally:
                v2.close()

    run(main())


def test_tcp_client_link_reconnects_with_back_off_after_a_reset():
    async def main():
        server = TcpServerTransport(LinkUrl("tcpin", "127.0.0.1", 0))
        v = ScriptedVehicle(4, None, link=server)  # SITL-like: listens on TCP, answers who connects
        await v.start()
        v.components[191].params["WIFI_TXPWR"] = Param(0.0)
        try:
            url = LinkUrl("tcpout", "127.0.0.1", server.local_address[1])
            async with Fleet.open(
                FleetConfig(link=LinkConfig(links=(url,)), origin=ORIGIN)
            ) as fleet:
                assert await until(lambda: v.gcs is not None, 3.0)  # our heartbeat reached it
                await _ready(fleet, [v])
                assert (await fleet.params.set(4, 191, "WIFI_TXPWR", 3.0)).ok
                for s in list(server.streams.values()):
                    s.close()  # the vehicle side resets the connection
                info = fleet.link.links[str(url)]
                assert await until(lambda: info.stats.reconnects >= 1, 5.0)
                v.gcs = None
                assert await until(lambda: v.gcs is not None, 3.0)
                v.heartbeat(1)
                v.heartbeat(191)
                r = await fleet.params.set(4, 191, "WIFI_TXPWR", 8.0)
                assert r.ok
        finally:
            v.close()

    run(main())


# --- serial: all FAPs on one line (a pty pair), the FGW on UDP ------------------------------------


class PtyLine:
    """The radio's side of a serial line: the pty master; every FAP on it hears everything."""

    def __init__(self, fd: int):
        self.fd = fd
        self.framer = StreamFramer()
        self.ports: list[PtyPort] = []

    def start(self) -> None:
        os.set_blocking(self.fd, False)
        asyncio.get_running_loop().add_reader(self.fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 65536)
        except (BlockingIOError, OSError):
            return
        for frame in self.framer.feed(data):
            for p in self.ports:
                p.on_receive(frame, ("line", 0))

    def port(self) -> PtyPort:
        p = PtyPort(self)
        self.ports.append(p)
        return p

    def close(self) -> None:
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(self.fd)
        os.close(self.fd)


class PtyPort:
    def __init__(self, line: PtyLine):
        self.line, self.url, self.local_address = line, None, ("line", 0)
        self.on_receive = lambda d, a: None

    async def start(self, on_receive, on_state):
        self.on_receive = on_receive

    def send(self, data, peer):
        with contextlib.suppress(OSError):  # the line was closed (unplugged)
            os.write(self.line.fd, data)

    def default_peers(self):
        return [("fleet", 0)]

    def close(self):
        pass


def test_serial_line_with_every_fap_beside_the_fgw_on_udp():
    async def main():
        master, slave = os.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        line = PtyLine(master)
        cfg = FleetConfig(
            link=LinkConfig(
                listen=parse_link_url("udpin://127.0.0.1:0"),
                links=(parse_link_url(f"serial://{name}:57600"),),
            ),
            origin=ORIGIN,
        )
        try:
            async with Fleet.open(cfg) as fleet:
                line.start()
                faps = [
                    await ScriptedVehicle(s, ("fleet", 0), link=line.port()).start()
                    for s in (2, 3, 4)
                ]
                fgw = await ScriptedVehicle(1, fleet.link.local_address).start()
                for v in faps:
                    v.components[191].params["WIFI_TXPWR"] = Param(0.0)
                await _ready(fleet, [fgw, *faps])
                serial_name = f"serial://{name}:57600"
                for s in (2, 3, 4):
                    assert fleet.link.components[(s, 191)].link == serial_name
                assert fleet.link.components[(1, 1)].link.startswith("udpin://")
                results = await fleet.params.set_many(
                    [(s, 191) for s in (2, 3, 4)], "WIFI_TXPWR", 11.0
                )
                assert all(r.ok for r in results.values())
                assert all(v.components[191].params["WIFI_TXPWR"].value == 11.0 for v in faps)
                st_ = fleet.link.links[serial_name].stats
                assert st_.rx_frames >= 9 and st_.tx_frames >= 3 and st_.errors == 0
                fgw.close()
        finally:
            line.close()
            os.close(slave)

    run(main())


# --- the fast decoder --------------------------------------------------------------------------


def test_the_fast_decoder_builds_what_pymavlink_builds():
    from fgwp_mav.benchmarks.fleet import traffic_mix
    from fleet.codec import decode_frame as fast_decode

    mav = mavlink2.MAVLink(None, srcSystem=7, srcComponent=191)
    extra = [
        mav.param_value_encode(b"WIFI_TXPWR", 12.5, 9, 3, 1),
        mav.command_ack_encode(176, 0, 0, 0, 255, 190),
        mav.named_value_float_encode(5, b"DEM_MBPS", 0.0),
        mav.heartbeat_encode(0, 0, 0, 0, 0),
    ]
    frames = traffic_mix(3) + [bytes(m.pack(mav)) for m in extra]
    ref = mavlink2.MAVLink(None)
    checked = 0
    for f in frames:
        a, b = fast_decode(f), ref.decode(bytearray(f))
        assert a is not None
        assert a.to_dict() == b.to_dict() and a.get_type() == b.get_type()
        assert vars(a._header) == vars(b._header) and a._crc == b._crc and a._msgbuf == b._msgbuf
        assert a._payload == b._payload
        checked += 1
    assert checked == len(frames)
    bad = bytearray(frames[0])
    bad[-1] ^= 0xFF
    assert fast_decode(bytes(bad)) is None  # pymavlink then says why
    arrays = mav.autopilot_version_encode(0, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)
    assert fast_decode(bytes(arrays.pack(mav))) is None  # arrays: pymavlink's


def test_bench_fleet_links_measures_every_transport_as_a_ratio(tmp_path):
    import json

    r = cli(
        "bench-fleet",
        "--links",
        "--vehicles",
        "5",
        "--seconds",
        "0.5",
        "--rounds",
        "2",
        "--out",
        str(tmp_path),
        timeout_s=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "bench-links.json").read_text())
    cases = {c["name"]: c for c in res["cases"]}
    assert set(cases) == {"udp", "udp+forward", "udp+forward+tlog", "tcp", "pty"}
    assert res["rounds"] == 2 and len(res["decoder_rounds_msgs_per_s"]) == 2
    for c in cases.values():
        assert c["msgs_handled"] > 100 and c["ratio_to_decoder"] > 0, c
        assert len(c["rounds_msgs_per_cpu_s"]) == 2 and c["ratio_to_udp"] > 0, c
    assert cases["udp"]["ratio_to_udp"] == 1.0
    assert cases["udp+forward"]["forwarded_frames"] > 0 and cases["udp"]["forwarded_frames"] == 0
    assert (
        cases["udp+forward+tlog"]["forwarded_frames"] > 0
        and "tlog records" in cases["udp+forward+tlog"]["note"]
    )
    assert (
        int(cases["udp+forward+tlog"]["note"].split()[0].replace(",", "")) > 100
    )  # the tlog really recorded
    assert "| pty |" in r.stdout


def test_a_port_sweep_raises_rate_limited_alarms_and_every_frame_is_counted():
    async def main():
        async with Fleet.open(udp_config()) as fleet:
            alarms = []
            fleet.on_alarm(lambda kind, text: alarms.append(text))
            v = await ScriptedVehicle(1, fleet.link.local_address).start()
            spoofers = [
                await ScriptedVehicle(1, fleet.link.local_address).start() for _ in range(16)
            ]
            try:
                await _ready(fleet, [v], need=(1,))
                for _ in range(5):
                    for sp in spoofers:  # 16 ports in turn: each frame a "new" conflicting address
                        sp.heartbeat(1)
                assert await until(lambda: fleet.link.counters["address_conflict"] == 80)
                assert len(alarms) == 1  # not one per frame: the rest counted, said in the next
                assert fleet.link.counters["alarm_suppressed"] == 79
            finally:
                v.close()
                for sp in spoofers:
                    sp.close()

    run(main())


def test_serial_unplugged_mid_flight_the_faps_fail_over_to_udp_and_the_line_is_reopened():
    async def main():
        master, slave = os.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        line = PtyLine(master)
        serial_name = f"serial://{name}:57600"
        cfg = FleetConfig(
            link=LinkConfig(
                listen=parse_link_url("udpin://127.0.0.1:0"), links=(parse_link_url(serial_name),)
            ),
            origin=ORIGIN,
        )
        async with Fleet.open(cfg) as fleet:
            line.start()
            udp_url = LinkUrl("udpout", *fleet.link.local_address)
            faps = [
                await ScriptedVehicle(
                    s, ("tee", 0), link=Tee(line.port(), UdpTransport(udp_url))
                ).start()
                for s in (2, 3)
            ]
            for v in faps:
                v.components[191].params["WIFI_TXPWR"] = Param(0.0)
            await _ready(fleet, faps)
            for v in faps:  # both links carry the same frames: both become routes
                v.heartbeat(191)
            assert await until(
                lambda: all(len(fleet.link.components[(s, 191)].routes) == 2 for s in (2, 3))
            ), {s: fleet.link.components[(s, 191)].routes for s in (2, 3)}
            for v in faps:
                for c in fleet.link.components.values():
                    if c.system_id == v.sysid:
                        c.link = (
                            serial_name  # reach them over the radio, as if it had been heard last
                        )
                        c.address = c.routes[serial_name].address
            line.close()  # the radio is unplugged: the daemon's serial end sees EIO / hang-up
            os.close(slave)
            info = fleet.link.links[serial_name]
            assert await until(lambda: fleet.link.counters["link_down"] >= 1, 5.0)
            assert all(fleet.link.components[(s, 191)].link.startswith("udpin://") for s in (2, 3))
            rs = await fleet.params.set_many([(2, 191), (3, 191)], "WIFI_TXPWR", 12.0)
            assert all(r.ok for r in rs.values())
            assert await until(
                lambda: info.stats.errors >= 1, 5.0
            )  # reopening, with back-off, fails for now
            for v in faps:
                v.close()

    run(main())


def test_the_daemon_refuses_a_bad_link_at_start_up_in_one_line_naming_the_variable(tmp_path):
    import subprocess
    import sys

    env = {**os.environ, "FGWP_MAVLINK__LINKS": '["serial:///dev/ttyUSB0"]'}
    r = subprocess.run(
        [sys.executable, "-m", "fgwp_mav.cli", "daemon", "--no-live"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=tmp_path,
    )
    assert r.returncode == 1, r.stderr
    err = r.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert (
        "FGWP_MAVLINK__LINKS" in err and "mavlink.links.0" in err and "baud rate is required" in err
    )
