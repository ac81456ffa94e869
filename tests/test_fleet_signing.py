"""MAVLink 2 signing on the fleet link: accepted with the key, rejected without, replay rejected,
timestamps persisted, the key never shown."""

from __future__ import annotations

import asyncio
import base64
import logging

import pytest
from aio import run, until
from scripted_vehicle import ScriptedVehicle
from test_fleet_link import ORIGIN

from fleet.fleet import Fleet, FleetConfig
from fleet.link import LinkConfig, MavLink, parse_endpoint
from fleet.signing import ONE_MINUTE_TICKS, Signer, SigningKey, SigningKeyError, TimestampStore

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "fleet.key"
    p.write_text(KEY.hex() + "\n")
    return p


def signed_config(key_file) -> FleetConfig:
    return FleetConfig(
        link=LinkConfig(listen=parse_endpoint("udpin:127.0.0.1:0")),
        origin=ORIGIN,
        signing_key_file=key_file,
    )


def test_key_file_formats_and_errors_never_show_the_key(tmp_path):
    raw, hx, b64 = tmp_path / "raw", tmp_path / "hex", tmp_path / "b64"
    raw.write_bytes(KEY)
    hx.write_text(KEY.hex())
    b64.write_text(base64.b64encode(KEY).decode())
    for p in (raw, hx, b64):
        k = SigningKey.from_file(p)
        assert k.secret == KEY and KEY.hex() not in repr(k) and "redacted" in repr(k)
    bad = tmp_path / "bad"
    bad.write_text(KEY.hex()[:60])
    with pytest.raises(SigningKeyError) as e:
        SigningKey.from_file(bad)
    assert str(bad) in str(e.value) and KEY.hex()[:60] not in str(e.value)
    with pytest.raises(SigningKeyError, match="missing"):
        SigningKey.from_file(tmp_path / "missing")


def test_signed_vehicle_accepted_and_our_frames_are_signed(key_file):
    async def main():
        async with Fleet.open(signed_config(key_file)) as fleet:
            v = await ScriptedVehicle(1, fleet.link.local_address, key=KEY).start()
            try:
                v.heartbeat()
                assert await until(lambda: fleet.registry.vehicle(1) is not None)
                # the vehicle's parser checks signatures with the key: it only sees good frames
                assert await until(
                    lambda: any(
                        m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 255 and m._signed
                        for m in v.received
                    ),
                    2.5,
                )
            finally:
                v.close()

    run(main())


def test_unsigned_and_wrongly_signed_frames_are_dropped_and_counted(key_file, caplog):
    caplog.set_level(logging.DEBUG)

    async def main():
        async with Fleet.open(signed_config(key_file)) as fleet:
            plain = await ScriptedVehicle(1, fleet.link.local_address).start()
            wrong = await ScriptedVehicle(2, fleet.link.local_address, key=OTHER_KEY).start()
            good = await ScriptedVehicle(3, fleet.link.local_address, key=KEY).start()
            try:
                plain.heartbeat()
                wrong.heartbeat()
                mav = plain.components[1].mav
                plain.send(
                    1, mav.radio_status_encode(200, 190, 100, 80, 70, 0, 0)
                )  # allowed unsigned
                good.heartbeat()
                assert await until(lambda: fleet.registry.vehicle(3) is not None)
                await asyncio.sleep(0.05)
                c = fleet.link.counters
                assert fleet.registry.vehicle(1) is None and fleet.registry.vehicle(2) is None
                assert c["unsigned"] == 1 and c["bad_signature"] == 1
                assert fleet.link.components[(1, 1)].packets == 1  # the RADIO_STATUS
            finally:
                for v in (plain, wrong, good):
                    v.close()

    run(main())
    text = " ".join(r.getMessage() for r in caplog.records)
    assert KEY.hex() not in text and KEY.hex()[:16] not in text


def test_replayed_frame_rejected_and_a_forged_timestamp_does_not_lock_the_stream(key_file):
    async def main():
        async with Fleet.open(signed_config(key_file)) as fleet:
            v = await ScriptedVehicle(1, fleet.link.local_address, key=KEY).start()
            try:
                mav = v.components[1].mav
                frame = mav.heartbeat_encode(2, 12, 1, 0, 4).pack(mav)
                v.send_raw(frame)
                assert await until(lambda: fleet.registry.vehicle(1) is not None)
                v.send_raw(frame)  # the same frame again: a replay
                assert await until(lambda: fleet.link.counters["replayed"] == 1)
                # a forged frame: far-future timestamp, garbage signature
                forged = bytearray(mav.heartbeat_encode(2, 12, 1, 0, 4).pack(mav))
                forged[-12:-6] = (2**47).to_bytes(6, "little")
                forged[-6:] = b"\x00" * 6
                v.send_raw(bytes(forged))
                assert await until(lambda: fleet.link.counters["bad_signature"] == 1)
                before = fleet.link.components[(1, 1)].packets
                v.heartbeat()  # the real stream goes on
                assert await until(lambda: fleet.link.components[(1, 1)].packets == before + 1)
            finally:
                v.close()

    run(main())


def test_signing_timestamp_persists_and_a_restart_never_reuses_one(key_file):
    async def main():
        async with Fleet.open(signed_config(key_file)) as fleet:
            for _ in range(5):
                fleet.send_heartbeat()
            return fleet.link.signer.last_timestamp

    last = run(main())
    store = TimestampStore(str(key_file) + ".timestamp")
    assert store.load() == last
    s2 = Signer(SigningKey(KEY), store, wall=lambda: 0.0)  # even with a clock stuck in 1970
    assert s2.next_timestamp() > last + ONE_MINUTE_TICKS


def test_signed_link_verifies_with_pymavlink_as_an_independent_check(tmp_path):
    """pymavlink's own signature check accepts what our link signs (a different implementation
    of the same algorithm)."""
    from pymavlink.dialects.v20 import common as mavlink2

    link = MavLink(LinkConfig(), signer=Signer(SigningKey(KEY)))
    frame = link.pack(link.codec.heartbeat_encode(6, 8, 0, 0, 4))
    rx = mavlink2.MAVLink(None)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = 0
    msgs = rx.parse_buffer(frame)
    assert msgs and msgs[0]._signed
    assert frame[0] == mavlink2.PROTOCOL_MARKER_V2
