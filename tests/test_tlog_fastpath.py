"""The fast paths of forwarding and tlog recording (fleet/packing.py, fleet/tlog.py's taps and
vectorised encoder): the same records, bytes and order as the record-by-record reference, every
frame of one datagram stamped with the datagram's time, sent frames recorded once, a writer that
fell behind dropping whole (time, bytes) pairs, and a burst bigger than a forward datagram cut
between frames."""

from __future__ import annotations

import asyncio
import random
import socket
import struct

from aio import run
from helpers import ORIGIN
from pymavlink.dialects.v20 import common as mavlink2
from test_tlog import frame, read_with_pymavlink

from fleet.link import FORWARD_DATAGRAM_BYTES, LinkConfig, MavLink
from fleet.packing import pack_datagrams
from fleet.registry import Registry
from fleet.tlog import (
    TlogConfig,
    TlogRecorder,
    encode_datagrams,
    read_records,
    split_frames,
)
from fleet.transport import parse_link_url

T0 = 1_797_337_800.0  # a UNIX time (2026-12-15)


def reference(
    times_s: list[float], datagrams: list[bytes], last_us: int, offset_s: float
) -> tuple[bytes, int, int, int]:
    """Datagram by datagram: its time in µs (never before the previous one, even a datagram that
    held no whole frame), then each of its frames after that stamp."""
    out, count, junk = b"", 0, 0
    for t, d in zip(times_s, datagrams, strict=True):
        last_us = max(int((t + offset_s) * 1e6), last_us)
        frames, j = split_frames(d)
        junk += j
        count += len(frames)
        out += b"".join(struct.pack(">Q", last_us) + f for f in frames)
    return out, count, last_us, junk


def test_frames_of_one_datagram_share_its_timestamp_and_stay_in_order(tmp_path):
    a, b, c, s = frame(1), frame(2, sysid=3), frame(3, sysid=4), frame(4, signed=True)
    times = [T0, T0 + 0.5, T0 + 0.25, T0 + 1.0]  # the third went backwards: clamped
    datagrams = [a + b + c, s, b"\x00junk" + a, c]
    blob, count, last_us, junk = encode_datagrams(times, datagrams)
    assert (count, junk) == (6, 5)
    path = tmp_path / "x.tlog"
    path.write_bytes(blob)
    records = list(read_records(path))
    assert [f for _, f in records] == [a, b, c, s, a, c]
    us0, us1 = int(T0 * 1e6), int((T0 + 0.5) * 1e6)
    assert [t for t, _ in records] == [us0, us0, us0, us1, us1, int((T0 + 1.0) * 1e6)]
    assert last_us == records[-1][0]
    msgs = read_with_pymavlink(path)  # pymavlink's own reader sees the same, signature and all
    assert [(m.get_srcSystem(), m.get_seq()) for m in msgs] == [
        (2, 1),
        (3, 2),
        (4, 3),
        (2, 4),
        (2, 1),
        (4, 3),
    ]
    assert [m._timestamp for m in msgs][:3] == [us0 / 1e6] * 3
    assert encode_datagrams([], []) == (b"", 0, 0, 0)
    assert encode_datagrams([], [], last_us=7) == (b"", 0, 7, 0)


def test_the_vectorised_encoder_matches_the_record_by_record_reference():
    rnd = random.Random(14)
    pool = [frame(i, sysid=2 + i % 5, signed=i % 7 == 0) for i in range(40)]
    checked = 0
    for _ in range(300):
        times, datagrams = [], []
        t = rnd.uniform(0, 100)
        for _ in range(rnd.randint(1, 30)):
            t += rnd.uniform(-0.01, 0.05)  # now and then a step back (clamped)
            kind = rnd.random()
            if kind < 0.6:
                d = rnd.choice(pool)
            elif kind < 0.75:
                d = b"".join(rnd.sample(pool, rnd.randint(0, 4)))
            elif kind < 0.85:
                d = bytes(rnd.randrange(256) for _ in range(rnd.randint(0, 30)))
            else:
                d = rnd.choice(pool)[: rnd.randint(0, 40)] + rnd.choice(pool)
            times.append(t)
            datagrams.append(d)
        last_us = rnd.choice([0, int(50e6), int(200e6)])
        want = reference(times, datagrams, last_us, 0.5)
        got = encode_datagrams(times, datagrams, last_us, 0.5)
        assert got == want, (times, datagrams, last_us)
        checked += want[1]
    assert checked > 3000


def test_the_taps_record_each_datagram_and_each_frame_sent_once_in_time_order(tmp_path):
    async def main() -> TlogRecorder:
        link = await MavLink(
            LinkConfig(
                listen=parse_link_url("udpin://127.0.0.1:0"),
                peers=(
                    parse_link_url("udpout://127.0.0.1:9"),
                    parse_link_url("udpout://127.0.0.1:10"),
                ),
            )
        ).open()
        try:
            rec = TlogRecorder(TlogConfig(tmp_path, min_free_mb=0, flush_period_s=0.02))
            rec.attach(link, Registry(ORIGIN))
            assert link.raw_observers == []  # mode "always": the taps, no observer call
            rec.start()
            link.datagram_received(frame(1) + frame(2), ("127.0.0.1", 14002))
            hb = link.codec.heartbeat_encode(mavlink2.MAV_TYPE_GCS, 0, 0, 0, 4)
            assert link.send(hb) == 3  # to system 2 and both peers: one record
            link.datagram_received(frame(3, sysid=3), ("127.0.0.1", 14003))
            await asyncio.sleep(0)
            await asyncio.to_thread(rec.stop)
            assert link.rx_tap is None and link.tx_tap is None
            return rec
        finally:
            link.close()

    rec = run(main(), 20)
    [path] = tmp_path.glob("*.tlog")
    msgs = read_with_pymavlink(path)
    assert [(m.get_srcSystem(), m.get_type()) for m in msgs] == [
        (2, "HEARTBEAT"),
        (2, "HEARTBEAT"),
        (255, "HEARTBEAT"),
        (3, "HEARTBEAT"),
    ]
    stamps = [m._timestamp for m in msgs]
    assert stamps[0] == stamps[1] <= stamps[2] <= stamps[3]  # one datagram, one time
    assert rec.counters["records"] == 4 and rec.counters["dropped_queue_full"] == 0


def test_a_writer_behind_drops_the_oldest_whole_pairs_and_counts_them(tmp_path):
    link = MavLink(LinkConfig())
    rec = TlogRecorder(TlogConfig(tmp_path, min_free_mb=0, queue_max_frames=50))
    rec.attach(link, Registry(ORIGIN))  # the writer not started: the tap only grows
    for i in range(120):
        link.datagram_received(frame(i), ("127.0.0.1", 14000))
    assert len(rec._tap) == 240  # time, bytes: never waited for, never dropped on the loop
    rec.start()
    rec.stop()
    assert rec.counters["dropped_queue_full"] == 70 and rec.counters["records"] == 50
    [path] = tmp_path.glob("*.tlog")
    assert [m.get_seq() for m in read_with_pymavlink(path)] == list(range(70, 120))  # the newest


def test_a_burst_bigger_than_a_datagram_is_cut_between_frames_in_order():
    frames = [frame(i % 256, sysid=2 + i % 3, signed=i % 4 == 0) for i in range(100)]
    datagrams = pack_datagrams(frames, 1200)
    assert len(datagrams) == 3 and all(len(d) <= 1200 for d in datagrams)
    for d, after in zip(
        datagrams, datagrams[1:], strict=False
    ):  # full: the next frame would not have fitted
        assert len(d) + len(split_frames(after)[0][0]) > 1200
    assert b"".join(datagrams) == b"".join(frames)
    for d in datagrams:  # whole frames only
        assert split_frames(d)[1] == 0
    assert [f for d in datagrams for f in split_frames(d)[0]] == frames
    big = bytes(300)
    assert pack_datagrams([frames[0], big, frames[1]], 200) == [frames[0], big, frames[1]]
    assert pack_datagrams(frames[:3], 1200) == [b"".join(frames[:3])]
    assert pack_datagrams([], 1200) == []


def test_a_burst_forwarded_in_one_loop_turn_arrives_whole_and_in_order():
    async def main() -> tuple[list[bytes], list[bytes]]:
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sink.bind(("127.0.0.1", 0))
        sink.setblocking(False)
        port = sink.getsockname()[1]
        link = await MavLink(
            LinkConfig(
                listen=parse_link_url("udpin://127.0.0.1:0"),
                forward=(parse_link_url(f"udpout://127.0.0.1:{port}"),),
                max_datagrams_per_s_per_peer=1e9,
            )
        ).open()
        sent = [frame(i, sysid=2 + i % 4, signed=i % 5 == 0) for i in range(120)]
        try:
            for i, f in enumerate(sent):  # one loop turn: flushed once, at its end
                link.datagram_received(f, ("127.0.0.1", 14002 + i % 4))
            got: list[bytes] = []
            loop = asyncio.get_running_loop()
            while len(b"".join(got)) < len(b"".join(sent)):
                got.append(await asyncio.wait_for(loop.sock_recv(sink, 65535), 5.0))
            return sent, got
        finally:
            link.close()
            sink.close()

    sent, got = run(main(), 20)
    assert got == pack_datagrams(sent, FORWARD_DATAGRAM_BYTES)  # one flush for the whole turn
    assert len(got) >= -(-len(b"".join(sent)) // FORWARD_DATAGRAM_BYTES) > 1
    assert all(len(d) <= FORWARD_DATAGRAM_BYTES for d in got)
    assert [f for d in got for f in split_frames(d)[0]] == sent  # unchanged, in order


def test_observed_frames_keep_their_order_when_the_wall_clock_steps_back(tmp_path):
    rec = TlogRecorder(TlogConfig(tmp_path, min_free_mb=0))  # fed by hand (the observer's path)
    for i, t in enumerate([T0, T0 + 1.0, T0 + 0.5, T0 + 2.0]):  # the clock stepped back once
        rec.observe("rx", frame(i), t)
    rec.start()
    rec.stop()
    [path] = tmp_path.glob("*.tlog")
    records = list(read_records(path))
    assert [r[1] for r in records] == [frame(i) for i in range(4)]  # as observed, not re-sorted
    us = [int(t * 1e6) for t in (T0, T0 + 1.0, T0 + 1.0, T0 + 2.0)]  # clamped, never backwards
    assert [r[0] for r in records] == us
