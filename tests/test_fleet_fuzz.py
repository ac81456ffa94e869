"""Fuzz: mutated frames through the link's receive path (decoder, counters, registry, param and
command clients). Nothing may raise, every datagram is accounted for, and the link still works
afterwards. Hypothesis draws 100 batches of 1 000 frames: at least 100 000 frames in all."""

from __future__ import annotations

import asyncio

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_fleet_link import ORIGIN

from fleet.commands import CommandClient
from fleet.link import LinkConfig, MavLink
from fleet.params import ParamClient
from fleet.registry import Registry
from fleet.signing import Signer, SigningKey

FRAMES_PER_BATCH = 1000
BATCHES = 100


def corpus(signed: bool) -> list[bytes]:
    """Valid frames of every type the fleet reads, from a few systems and components."""
    out = []
    for sysid in (1, 2, 7):
        tx = MavLink(
            LinkConfig(system_id=sysid, component_id=1),
            signer=Signer(SigningKey(bytes(32))) if signed else None,
        )
        c = tx.codec
        msgs = [
            c.heartbeat_encode(2, 12, 1 | 128, 6 << 16, 4),
            c.heartbeat_encode(2, 3, 1, 4, 4),
            c.global_position_int_encode(1000, 411687000, -86790000, 110000, 10000, 0, 0, 0, 0),
            c.position_target_global_int_encode(
                1000, 6, 0x0DF8, 411688000, -86791000, 20.0, 0, 0, 0, 0, 0, 0, 0, 0
            ),
            c.named_value_float_encode(1000, b"DEM_MBPS", 37.5),
            c.param_value_encode(b"WIFI_TXPWR", 12.0, 9, 1, 0),
            c.command_ack_encode(176, 0, 0, 0, 255, 190),
            c.sys_status_encode(0, 0, 0, 500, 11000, -1, 80, 0, 0, 0, 0, 0, 0),
            c.radio_status_encode(200, 190, 100, 80, 70, 0, 0),
        ]
        out += [tx.pack(m) for m in msgs]
    return out


def mutate(rng: np.random.Generator, frames: list[bytes]) -> bytes:
    f = bytearray(frames[rng.integers(len(frames))])
    kind = rng.integers(10)
    if kind == 0:  # bit flips
        for _ in range(rng.integers(1, 4)):
            i = rng.integers(len(f))
            f[i] ^= 1 << rng.integers(8)
    elif kind == 1:  # truncated
        f = f[: rng.integers(0, len(f))]
    elif kind == 2:  # over-long: random tail
        f += rng.integers(0, 256, rng.integers(1, 300), dtype=np.uint8).tobytes()
    elif kind == 3:  # random bytes
        f = bytearray(rng.integers(0, 256, rng.integers(0, 600), dtype=np.uint8).tobytes())
    elif kind == 4:  # header fields: length, flags, ids
        i = rng.choice([1, 2, 3, 5, 6, 7, 8, 9])
        f[i] = rng.integers(256)
    elif kind == 5:  # several frames in one datagram, one of them damaged
        parts = [bytearray(frames[rng.integers(len(frames))]) for _ in range(rng.integers(2, 5))]
        j = rng.integers(len(parts))
        parts[j][rng.integers(len(parts[j]))] ^= 0xFF
        f = bytearray(b"".join(parts))
    elif kind == 6:  # payload bytes replaced (NaN floats, absurd ints) with a recomputed CRC
        return _recrc(f, rng)
    elif kind == 7:  # empty or a lone start byte
        f = bytearray(rng.choice([b"", b"\xfd", b"\xfe", b"\xfd\xff"]))
    # 8, 9: the valid frame itself (replays, duplicates)
    return bytes(f)


def _recrc(f: bytearray, rng: np.random.Generator) -> bytes:
    """A frame whose payload is random but whose CRC is right: the decoder accepts it, the
    handlers must cope with the values (NaN demand, lat 300 degrees, ...)."""
    from pymavlink.dialects.v20 import common as mavlink2

    if f[0] != 0xFD or len(f) < 12:
        return bytes(f)
    n = f[1]
    signed = f[2] & 1
    body_end = 10 + n
    f[10:body_end] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    msgid = f[7] | f[8] << 8 | f[9] << 16
    if msgid not in mavlink2.mavlink_map:
        return bytes(f)
    crc = mavlink2.x25crc(bytes(f[1:body_end]))
    crc.accumulate(bytes([mavlink2.mavlink_map[msgid].crc_extra]))
    f[body_end : body_end + 2] = crc.crc.to_bytes(2, "little")
    if signed:
        f = f[: body_end + 2] + f[body_end + 2 :]  # the signature no longer matches: rejected
    return bytes(f)


def _new_link(signed: bool):
    link = MavLink(
        LinkConfig(max_datagrams_per_s_per_peer=1e9),
        signer=Signer(SigningKey(bytes(32))) if signed else None,
    )
    reg = Registry(ORIGIN)
    reg.attach(link)
    ParamClient(link)
    CommandClient(link)
    return link, reg


FRAMES = {False: corpus(False), True: corpus(True)}
SEEN = {"frames": 0}


@settings(
    max_examples=BATCHES,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(seed=st.integers(0, 2**32 - 1), signed=st.booleans(), n_addr=st.integers(1, 50))
def test_mutated_frames_never_raise_and_are_all_counted(seed, signed, n_addr):
    fuzz_batch(seed, signed, n_addr)


def fuzz_batch(seed: int, signed: bool, n_addr: int) -> None:
    async def main():
        link, reg = _new_link(signed)
        rng = np.random.default_rng(seed)
        addrs = [("127.0.0.1", 20000 + i) for i in range(n_addr)]
        for _ in range(FRAMES_PER_BATCH):
            link.datagram_received(mutate(rng, FRAMES[signed]), addrs[rng.integers(n_addr)])
        SEEN["frames"] += FRAMES_PER_BATCH
        c = link.counters
        assert c["datagrams"] + c["flood"] == FRAMES_PER_BATCH
        assert c["handler_error"] == 0 and c["parse_error"] == 0
        assert reg.counters["listener_error"] == 0
        assert sum(p.datagrams for p in link.peers.values()) == c["datagrams"]
        # every registry value that got in is plausible
        for v in reg.systems.values():
            if v.position is not None:
                g = v.position.value.geo
                assert (
                    -90 <= g.lat_deg <= 90
                    and -180 <= g.lon_deg <= 180
                    and abs(g.alt_amsl_m) <= 20000
                )
            if v.demand_mbps is not None:
                assert np.isfinite(v.demand_mbps.value) and v.demand_mbps.value >= 0
        # and the link still works: a clean heartbeat from a new system is heard
        fresh = MavLink(
            LinkConfig(system_id=42, component_id=1),
            signer=Signer(SigningKey(bytes(32))) if signed else None,
        )
        link.datagram_received(
            fresh.pack(fresh.codec.heartbeat_encode(2, 12, 1, 0, 4)), ("127.0.0.1", 1)
        )
        assert reg.vehicle(42) is not None

    asyncio.run(main())


def test_fuzz_volume_is_at_least_100k_frames():
    # after the hypothesis batches (file order); run alone, it fuzzes the whole volume itself
    seed = 0
    while SEEN["frames"] < 100_000:
        fuzz_batch(seed, bool(seed % 2), 1 + seed % 50)
        seed += 1
    assert SEEN["frames"] >= 100_000
