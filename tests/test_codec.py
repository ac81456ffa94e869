"""fleet/codec.py: MAVLink 2 frames without any environment variable, one Sink, the fast packer
byte-identical to pymavlink, the receive helpers, and MAVLink 2 for mavutil in one place."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from fleet import LinkConfig, MavLink, SigningKey
from fleet.codec import (
    Sink,
    decode_datagram,
    decode_one,
    enable_signing,
    is_single_frame,
    new_codec,
    pack,
    parse_datagram,
    set_signing_timestamp,
)

ROOT = Path(__file__).resolve().parents[1]


def _fresh_python(code: str) -> subprocess.CompletedProcess[str]:
    """``code`` in a new interpreter whose environment has no MAVLINK20."""
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


def test_frames_are_mavlink2_without_the_environment_variable():
    """The dialects.v20 import alone gives MAVLink 2: the link's frames start with 0xFD and nothing
    in the fleet package sets MAVLINK20 (mavutil, imported plainly, would still be MAVLink 1)."""
    r = _fresh_python("""
        import os
        from fleet import LinkConfig, MavLink
        from fleet.codec import new_codec, pack
        link = MavLink(LinkConfig())
        frame = link.pack(link.codec.heartbeat_encode(6, 8, 0, 0, 4))
        c = new_codec(3, 191)
        other = pack(c.named_value_float_encode(0, b"DEM_MBPS", 1.0), c)
        assert "MAVLINK20" not in os.environ, "the fleet package set MAVLINK20"
        from pymavlink import mavutil
        dialect = type(link.codec).__module__.split(".")[-2]
        print(frame[0], other[0], dialect, mavutil.mavlink.WIRE_PROTOCOL_VERSION)
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [str(mavlink2.PROTOCOL_MARKER_V2)] * 2 + ["v20", "1.0"]


def test_import_mavutil_selects_mavlink2_even_after_a_plain_import():
    r = _fresh_python("""
        from pymavlink import mavutil as plain
        assert plain.mavlink.WIRE_PROTOCOL_VERSION == "1.0"
        from fleet.codec import import_mavutil
        mavutil = import_mavutil()
        mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        frame = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
        print(mavutil.mavlink.WIRE_PROTOCOL_VERSION, frame[0])
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["2.0", str(mavlink2.PROTOCOL_MARKER_V2)]


def test_one_sink_and_one_place_for_mavlink20():
    """Every codec of the link writes into fleet.codec.Sink; no other Sink class and no MAVLINK20
    outside fleet/codec.py in the fleet, the service, the sim and the tests."""
    link = MavLink(LinkConfig())
    assert all(isinstance(c.file, Sink) for c in (link.codec, link._rx, link._fwd_rx))
    offenders = []
    for top in ("fleet", "fgwp_mav", "sim", "tests"):
        for p in (ROOT / top).rglob("*.py"):
            if p.name in ("codec.py", "test_codec.py"):
                continue
            text = p.read_text()
            if re.search(r"class _?Sink\b", text) or "MAVLINK20" in text:
                offenders.append(str(p.relative_to(ROOT)))
    assert offenders == []


def test_pack_is_byte_identical_to_pymavlink_and_advances_seq():
    ours, ref = new_codec(7, 191), mavlink2.MAVLink(None, srcSystem=7, srcComponent=191)
    msgs = [
        ours.heartbeat_encode(2, 12, 129, 6 << 16, 4),
        ours.named_value_float_encode(5, b"DEM_MBPS", 12.5),
        ours.param_set_encode(2, 191, b"WIFI_TXPWR", 10.0, 9),
        ours.global_position_int_encode(1, 411687000, -86790000, 110000, 10000, 0, 0, 0, 0),
        # arrays: pymavlink's framing
        ours.autopilot_version_encode(0, 0, 0, 0, 0, [1] * 8, [2] * 8, [3] * 8, 0, 0, 1),
    ]
    for i, m in enumerate(msgs):
        assert pack(m, ours) == bytes(m.pack(ref)), m.get_type()
        ref.seq = (ref.seq + 1) % 256
        assert ours.seq == i + 1


def test_signed_packing_goes_through_pymavlink_and_verifies():
    key = bytes(range(32))
    ours = new_codec(3, 1)
    enable_signing(ours, key, link_id=2)
    set_signing_timestamp(ours, 1000)
    frame = pack(ours.heartbeat_encode(6, 8, 0, 0, 4), ours)
    assert frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    assert frame[-13] == 2  # the link id leads the signature
    assert is_single_frame(frame)
    rx = mavlink2.MAVLink(None)
    rx.signing.secret_key = key
    m = decode_one(rx, frame)
    assert m.get_type() == "HEARTBEAT" and m._signed
    link = MavLink(LinkConfig(), key=SigningKey(key))
    assert link.pack(link.codec.heartbeat_encode(6, 8, 0, 0, 4))[2] & mavlink2.MAVLINK_IFLAG_SIGNED


def test_receive_helpers_bad_crc_and_a_frame_cut_short():
    tx = new_codec(4, 1)
    frame = pack(tx.heartbeat_encode(2, 12, 129, 0, 4), tx)
    assert is_single_frame(frame)
    assert not is_single_frame(frame + frame) and not is_single_frame(frame[:-1])
    bad = bytearray(frame)
    bad[-1] ^= 0xFF
    rx = new_codec(robust_parsing=True)
    assert decode_one(rx, bytes(bad)).get_type() == "BAD_DATA"
    assert decode_one(rx, frame).get_type() == "HEARTBEAT"
    second = pack(tx.heartbeat_encode(2, 12, 129, 0, 4), tx)
    msgs, left = parse_datagram(rx, frame + second[:7])
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] and left == 7
    msgs, left = parse_datagram(rx, second)  # the parser started afresh: the cut frame is gone
    assert [m.get_seq() for m in msgs] == [1] and left == 0


def test_decode_datagram_takes_the_fast_path_for_one_frame_and_the_parser_for_the_rest():
    tx, rx = new_codec(4, 1), new_codec(robust_parsing=True)
    one, two = (pack(tx.heartbeat_encode(2, 12, 129, 0, 4), tx) for _ in range(2))
    msgs, left = decode_datagram(rx, one)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] and left == 0
    assert msgs[0]._msgbuf == bytearray(one)
    bad = bytearray(one)
    bad[-2] ^= 0xFF
    msgs, left = decode_datagram(rx, bytes(bad))
    assert [m.get_type() for m in msgs] == ["BAD_DATA"] and "CRC" in msgs[0].reason
    msgs, left = decode_datagram(rx, one + two + two[:5])
    assert [m.get_seq() for m in msgs] == [0, 1] and left == 5
