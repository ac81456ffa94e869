"""fleet.codec.pack_param_sets (one PARAM_SET re-addressed per target) against pymavlink's encoder,
byte for byte, signed and unsigned, every param type; its frames through pymavlink's parser and
pymavlink's x25crc; the link's send_param_sets against send(); set_many's batched first writes."""

from __future__ import annotations

import asyncio
import struct

import pytest
from aio import run, until
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc
from scripted_vehicle import Param
from test_fleet_link import _ready, config, fleet_and_vehicles

from fleet.codec import enable_signing, new_codec, pack_param_sets
from fleet.link import LinkConfig, MavLink
from fleet.params import ParamStatus, ParamType
from fleet.signing import Signer, SigningKey, Verifier
from fleet.transport import memory_pair

KEY = bytes(range(7, 39))
ids = st.integers(0, 255)
targets_st = st.lists(st.tuples(ids, ids), max_size=12)
values = st.floats(width=32)  # every float32, NaN and the infinities among them
param_ids = st.binary(max_size=20)  # '16s': shorter ones padded, longer ones cut, as pymavlink does
param_types = st.integers(0, 255)  # MAV_PARAM_TYPE 1..10, and 0 (its payload ends in the targets)
signing_st = st.none() | st.tuples(
    st.binary(min_size=32, max_size=32), ids, st.integers(0, 2**48 - 2)
)


def _codec_pair(src: tuple[int, int], seq: int, signing):
    out = []
    for _ in range(2):
        c = new_codec(*src)
        c.seq = seq
        if signing is not None:
            key, link_id, ts = signing
            enable_signing(c, key, link_id)
            c.signing.timestamp = ts
        out.append(c)
    return out


def _pymavlink_frames(codec, targets, param_id, value, ptype) -> list[bytes]:
    """The oracle: pymavlink's encoder, one frame after another (as MAVLink.send advances seq)."""
    frames = []
    for s, c in targets:
        frames.append(codec.param_set_encode(s, c, param_id, value, ptype).pack(codec))
        codec.seq = (codec.seq + 1) % 256
    return frames


@settings(max_examples=300, deadline=None)
@given(
    src=st.tuples(ids, ids),
    seq=ids,
    targets=targets_st,
    param_id=param_ids,
    value=values,
    ptype=param_types,
    signing=signing_st,
)
def test_batch_is_byte_identical_to_pymavlinks_encoder(
    src, seq, targets, param_id, value, ptype, signing
):
    ours, theirs = _codec_pair(src, seq, signing)
    got = pack_param_sets(ours, targets, param_id, value, ptype)
    want = _pymavlink_frames(theirs, targets, param_id, value, ptype)
    assert got == want
    assert ours.seq == theirs.seq
    assert ours.signing.timestamp == theirs.signing.timestamp


@settings(max_examples=50, deadline=None)
@given(targets=targets_st, value=values, ptype=param_types, start=st.integers(0, 2**40))
def test_batch_signs_each_frame_with_the_timestamp_it_is_given(targets, value, ptype, start):
    """The link's signer gives each frame its timestamp (link.pack sets it before packing)."""
    ours, theirs = _codec_pair((255, 190), 0, (KEY, 3, 0))
    ticks = iter(range(start, start + 3 * len(targets) + 3, 3))
    got = pack_param_sets(ours, targets, b"WIFI_TXPWR", value, ptype, lambda: next(ticks))
    want = []
    for i, (s, c) in enumerate(targets):
        theirs.signing.timestamp = start + 3 * i
        want.append(theirs.param_set_encode(s, c, b"WIFI_TXPWR", value, ptype).pack(theirs))
        theirs.seq = (theirs.seq + 1) % 256
    assert got == want
    assert [int.from_bytes(f[-12:-6], "little") for f in got] == [
        start + 3 * i for i in range(len(targets))
    ]


def test_values_a_float32_cannot_hold_raise_as_in_pymavlink_and_change_nothing():
    ours, theirs = _codec_pair((255, 190), 17, None)
    for bad in (1e39, -3.5e38):
        with pytest.raises(OverflowError):
            theirs.param_set_encode(2, 1, b"X", bad, 9).pack(theirs)
        with pytest.raises(OverflowError):
            pack_param_sets(ours, [(2, 1)], b"X", bad, 9)
    with pytest.raises(struct.error):
        pack_param_sets(ours, [(256, 1)], b"X", 1.0, 9)
    assert ours.seq == 17


@settings(max_examples=100, deadline=None)
@given(
    targets=st.lists(st.tuples(ids, ids), min_size=1, max_size=8),
    param_id=st.text("ABCDEFGHIJKLMNOPQRSTUVWXYZ_0123456789", min_size=1, max_size=16),
    value=st.floats(width=32, allow_nan=False),
    ptype=st.sampled_from([t.value for t in ParamType]),
    signed=st.booleans(),
    flip=st.integers(0, 10_000),
)
def test_frames_roundtrip_through_pymavlinks_parser_and_a_flipped_bit_is_caught(
    targets, param_id, value, ptype, signed, flip
):
    tx = new_codec(255, 190)
    if signed:
        enable_signing(tx, KEY, 1)
        tx.signing.timestamp = 10**9
    frames = pack_param_sets(tx, targets, param_id.encode(), value, ptype)
    rx = new_codec(robust_parsing=True)
    got = rx.parse_buffer(b"".join(frames)) or []
    assert [m.get_type() for m in got] == ["PARAM_SET"] * len(targets)
    verifier = Verifier(SigningKey(KEY), lambda: 10**9)
    for m, f, (s, c) in zip(got, frames, targets, strict=True):
        assert (m.target_system, m.target_component, m.param_id) == (s, c, param_id)
        assert (m.param_type, m.get_srcSystem(), m.get_srcComponent()) == (ptype, 255, 190)
        assert m.param_value == value
        end = len(f) - (13 if signed else 0)  # the CRC by pymavlink's own x25crc
        crc = x25crc(f[1 : end - 2])
        crc.accumulate(bytes([mavlink2.MAVLink_param_set_message.crc_extra]))
        assert crc.crc == int.from_bytes(f[end - 2 : end], "little")
        if signed:
            assert verifier.check(bytes(f), 255, 190, True, m.get_msgId()) is None
    f = bytearray(frames[0])
    i = 1 + flip % (len(f) - 1)  # any byte after the magic
    f[i] ^= 1 << (flip % 8)
    if signed and i >= len(f) - 13:  # the signature block: the signature check catches it
        assert verifier.check(bytes(f), 255, 190, True, mavlink2.MAVLINK_MSG_ID_PARAM_SET)
        return
    bad = new_codec(robust_parsing=True).parse_buffer(bytes(f)) or []
    assert not [m for m in bad if m.get_type() == "PARAM_SET"]


def _linked(signer: Signer | None) -> tuple[MavLink, list[bytes]]:
    link = MavLink(LinkConfig(system_id=255, component_id=190), signer=signer)
    sent: list[bytes] = []
    link.raw_observers.append(lambda d, data, name, t: sent.append(bytes(data)))
    return link, sent


@pytest.mark.parametrize("signed", [False, True])
def test_link_send_param_sets_sends_what_send_would_and_counts_alike(signed):
    """The same frames over the wire as send() one by one (a fixed wall clock for the signer)."""

    def signer():
        return Signer(SigningKey(KEY), wall=lambda: 1.8e9) if signed else None

    async def main():
        (one, one_sent), (many, many_sent) = _linked(signer()), _linked(signer())
        for link in (one, many):
            a, _ = memory_pair()
            await link.open(a)
        targets = [(s, c) for s in (2, 3, 200) for c in (1, 191)]
        for s, c in targets:
            one.send(one.codec.param_set_encode(s, c, b"WIFI_TXPWR", 12.5, 9), s, c)
        assert many.send_param_sets(targets, b"WIFI_TXPWR", 12.5, 9) == [1] * len(targets)
        assert many_sent == one_sent and len(one_sent) == len(targets)
        assert many.counters["sent"] == one.counters["sent"] == len(targets)
        assert list(many._recent_sent) == list(one._recent_sent)  # our echoes recognised alike
        many.close()
        assert many.send_param_sets(targets, b"X", 1.0, 9) == [0] * len(targets)
        assert many.counters["send_closed"] == len(targets)
        one.close()

    run(main())


def test_set_many_writes_every_target_once_then_confirms_and_waits_for_a_write_under_way():
    """Over UDP against scripted vehicles: the first PARAM_SET of each target goes out in one batch,
    each confirmed by its echo; a target whose parameter is being written already waits for that
    write (the per-parameter lock), and a refused one is not written."""

    async def main():
        async with fleet_and_vehicles(3, cfg=config(param_timeout_s=0.3)) as (fleet, vs):
            for v in vs:
                v.components[191].params["WIFI_TXPWR"] = Param(0.0)
            await _ready(fleet, vs)
            frames: list[bytes] = []
            fleet.link.raw_observers.append(
                lambda d, data, n, t: d == "tx" and data[7] == 23 and frames.append(data)
            )
            fleet.params.refuse = lambda s: "two vehicles, one id" if s == 3 else None
            first = asyncio.create_task(fleet.params.set(1, 191, "WIFI_TXPWR", 5.0))
            await asyncio.sleep(0)  # the write to 1 under way, holding its lock
            before = fleet.params.counters["set_sent"]
            res = await fleet.params.set_many(
                [(v.sysid, 191) for v in vs], "WIFI_TXPWR", 9.0, ParamType.REAL32
            )
            assert (await first).ok
            assert res[(1, 191)].ok and res[(2, 191)].ok, res
            assert res[(1, 191)].attempts == 1  # after the 5.0 was confirmed, not mixed with it
            assert res[(3, 191)].status is ParamStatus.REFUSED
            assert vs[0].components[191].params["WIFI_TXPWR"].value == 9.0  # after the 5.0
            assert vs[1].components[191].params["WIFI_TXPWR"].value == 9.0
            assert vs[2].components[191].params["WIFI_TXPWR"].value == 0.0
            assert fleet.params.counters["set_sent"] - before == 2
            assert sorted(f[14] for f in frames) == [1, 1, 2]  # 1: the 5.0, then the 9.0
            assert not fleet.params._waiters and not any(
                lk.locked() for lk in fleet.params._locks.values()
            )

    run(main())


def test_set_many_retries_a_batched_target_that_did_not_echo():
    async def main():
        async with fleet_and_vehicles(2, cfg=config(param_timeout_s=0.1, param_retries=5)) as (
            fleet,
            vs,
        ):
            for v in vs:
                v.components[191].params["WIFI_TXPWR"] = Param(0.0)
            await _ready(fleet, vs)
            vs[0].loss = 1.0  # nothing from vehicle 1 gets through...
            task = asyncio.create_task(
                fleet.params.set_many([(v.sysid, 191) for v in vs], "WIFI_TXPWR", 4.0)
            )
            assert await until(lambda: fleet.params.counters["set_retry"] >= 1, 5.0)
            vs[0].loss = 0.0  # ...until a retry
            res = await asyncio.wait_for(task, 10)
            assert all(r.ok for r in res.values()), res
            assert res[(1, 191)].attempts > 1 and res[(2, 191)].attempts == 1

    run(main())


def test_set_many_cancelled_at_once_leaves_no_lock_taken_and_no_waiter():
    """Cancelled right after its batch went out, before any echo: every parameter's lock free
    again and no echo awaited, so the next write is neither blocked nor confused."""

    async def main():
        async with fleet_and_vehicles(2, cfg=config(param_timeout_s=0.3)) as (fleet, vs):
            for v in vs:
                v.components[191].params["WIFI_TXPWR"] = Param(0.0)
            await _ready(fleet, vs)
            targets = [(v.sysid, 191) for v in vs]
            task = asyncio.create_task(fleet.params.set_many(targets, "WIFI_TXPWR", 3.0))
            await asyncio.sleep(0)  # the batch is out, the confirmations waiting
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            assert not fleet.params._busy and not fleet.params._waiters
            assert not any(lk.locked() for lk in fleet.params._locks.values())
            res = await asyncio.wait_for(fleet.params.set_many(targets, "WIFI_TXPWR", 6.0), 10)
            assert all(r.ok and r.attempts == 1 for r in res.values()), res

    run(main())


def test_set_many_with_an_id_no_frame_holds_goes_one_by_one_and_leaves_nothing_held():
    """System 300 cannot be framed: it goes through set() as it always did (never heard: no
    route, so nothing is framed, and it times out); the batch still writes system 1."""

    async def main():
        async with fleet_and_vehicles(1, cfg=config(param_timeout_s=0.1, param_retries=0)) as (
            fleet,
            vs,
        ):
            vs[0].components[191].params["WIFI_TXPWR"] = Param(0.0)
            await _ready(fleet, vs)
            res = await fleet.params.set_many([(1, 191), (300, 191)], "WIFI_TXPWR", 2.0)
            assert res[(1, 191)].ok and res[(300, 191)].status is ParamStatus.TIMED_OUT
            assert fleet.link.counters["no_route"] >= 1
            assert not fleet.params._busy and not fleet.params._waiters
            assert not any(lk.locked() for lk in fleet.params._locks.values())

    run(main())
