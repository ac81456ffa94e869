"""Everything pymavlink-specific in one place: the codec objects, framing (a fast packer and a fast
decoder for the hot paths), the receive parser, signing set-up, and the frame details the link
reads from pymavlink's messages (header, CRC, raw bytes: private attributes of pymavlink).

MAVLink 2 is selected by importing ``pymavlink.dialects.v20`` (its ``WIRE_PROTOCOL_VERSION`` is
"2.0" whatever the environment says); the process-wide ``MAVLINK20`` variable only matters to
``pymavlink.mavutil``, which reads it when it is imported and when it switches dialects. The
product does not use mavutil; :func:`import_mavutil` is the one place that selects MAVLink 2 for
it (tools and tests that talk to us through mavutil).

- :func:`new_codec`: a pymavlink ``MAVLink`` object for one (system, component), writing nowhere
  (:class:`Sink`): we send the bytes ourselves, over :mod:`fleet.transport`.
- :func:`pack`: byte-for-byte what pymavlink's ``msg.pack(codec)`` produces for messages without
  array fields (a test checks this), in about a third of the time: one ``struct`` call for the
  payload, one for the header, the CRC in C (``fastcrc``, which pymavlink itself uses). Signed
  codecs and messages with arrays go through pymavlink. Advances ``codec.seq`` like ``send`` does.
- :func:`decode_frame`: one unsigned frame of a message without arrays (char strings allowed):
  the same message object pymavlink's ``MAVLink.decode`` builds (a test compares them field by
  field), in about half the time; anything else returns None and goes through pymavlink.
"""

from __future__ import annotations

import hashlib
import os
import re
import struct
from collections.abc import Callable, Sequence
from functools import cache
from types import ModuleType
from typing import Any

from fastcrc import crc16
from pymavlink.dialects.v20 import common as mavlink2

Message = Any  # a pymavlink MAVLink_message

MAGIC_V2 = mavlink2.PROTOCOL_MARKER_V2
MAGIC_V1 = mavlink2.PROTOCOL_MARKER_V1
IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
HEADER_LEN_V2 = mavlink2.HEADER_LEN_V2  # magic, len, incompat, compat, seq, sys, comp, id (3 bytes)
CHECKSUM_LEN = 2
SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
MAVError = mavlink2.MAVError


class Sink:
    """The file object pymavlink wants for a codec; we send the bytes ourselves."""

    def write(self, b: bytes) -> None:
        pass


def new_codec(system_id: int = 0, component_id: int = 0, *, robust_parsing: bool = False) -> Any:
    """A pymavlink MAVLink 2 codec for (``system_id``, ``component_id``) that writes nowhere:
    build messages with it (``codec.heartbeat_encode(...)``), frame them with :func:`pack`."""
    codec = mavlink2.MAVLink(Sink(), srcSystem=system_id, srcComponent=component_id)
    codec.robust_parsing = robust_parsing
    return codec


def import_mavutil() -> ModuleType:
    """``pymavlink.mavutil`` with MAVLink 2 selected (it reads ``MAVLINK20`` at import and when
    switching dialects; if it was imported before, its dialect is re-selected)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil


# --- signing (outgoing; incoming frames are checked by fleet.signing.Verifier) -----------------


def enable_signing(codec: Any, secret_key: bytes, link_id: int) -> None:
    """Sign every frame ``codec`` packs with ``secret_key`` on ``link_id``."""
    codec.signing.secret_key = secret_key
    codec.signing.sign_outgoing = True
    codec.signing.link_id = link_id


def set_signing_timestamp(codec: Any, timestamp: int) -> None:
    """The timestamp (10 us units since 2015) of the next signed frame."""
    codec.signing.timestamp = timestamp


# --- the frame details of a received message (pymavlink's private attributes) -----------------


def frame_of(m: Message) -> tuple[Any, int, bytearray]:
    """(header, CRC, raw frame bytes) of a message pymavlink or :func:`decode_frame` decoded; the
    header has ``srcSystem``, ``srcComponent``, ``seq``, ``msgId`` and ``incompat_flags``."""
    return m._header, m._crc, m._msgbuf


# --- receive: one frame fast, anything else through pymavlink's parser --------------------------

_FRAME_OVERHEAD = HEADER_LEN_V2 + CHECKSUM_LEN  # 12 bytes besides the payload
_SIGNED_OVERHEAD = _FRAME_OVERHEAD + SIGNATURE_LEN  # 25


def is_single_frame(data: bytes) -> bool:
    """Is ``data`` exactly one MAVLink 2 frame (signed or not), by its header?"""
    n = len(data)
    return (
        n >= _FRAME_OVERHEAD
        and data[0] == MAGIC_V2
        and not data[2] & ~IFLAG_SIGNED
        and n == data[1] + (_SIGNED_OVERHEAD if data[2] & IFLAG_SIGNED else _FRAME_OVERHEAD)
    )


def decode_datagram(rx: Any, data: bytes) -> tuple[list[Message], int]:
    """Every message in one datagram (or one frame from a stream) and how many bytes were left over
    (a frame cut short): the usual datagram, exactly one MAVLink 2 frame, without the byte parser
    (:func:`decode_one`); anything else through it (:func:`parse_datagram`). Errors other than
    pymavlink's own (which become ``BAD_DATA`` messages) raise."""
    n = len(data)  # is_single_frame and decode_one, inline: this runs for every datagram
    if (
        n >= _FRAME_OVERHEAD
        and data[0] == MAGIC_V2
        and not data[2] & ~IFLAG_SIGNED
        and n == data[1] + (_SIGNED_OVERHEAD if data[2] & IFLAG_SIGNED else _FRAME_OVERHEAD)
    ):
        m = decode_frame(data)
        if m is None:
            try:
                m = rx.decode(bytearray(data))
            except mavlink2.MAVError as e:
                m = mavlink2.MAVLink_bad_data(bytearray(data), e.message)
        return [m], 0
    return parse_datagram(rx, data)


def decode_one(rx: Any, data: bytes) -> Message:
    """The message in one whole frame (:func:`is_single_frame`): the fast decoder, else pymavlink's
    (a ``BAD_DATA`` message naming the problem, e.g. a bad CRC). Other errors raise."""
    m = decode_frame(data)
    if m is not None:
        return m
    try:
        return rx.decode(bytearray(data))
    except mavlink2.MAVError as e:
        return mavlink2.MAVLink_bad_data(bytearray(data), e.message)


def parse_datagram(rx: Any, data: bytes) -> tuple[list[Message], int]:
    """Every frame in ``data`` (pymavlink's byte parser, ``robust_parsing``) and how many bytes were
    left over (a frame cut short); the parser starts afresh for the next datagram. Errors raise
    after the reset."""
    try:
        return rx.parse_buffer(data) or [], rx.buf_len()
    finally:
        reset_parser(rx)


def reset_parser(rx: Any) -> None:
    """Forget any partial frame in ``rx``'s byte parser."""
    rx.buf = bytearray()
    rx.buf_index = 0
    rx.expected_length = mavlink2.HEADER_LEN_V1 + 2


# --- the fast packer ----------------------------------------------------------------------------

_HEADER = struct.Struct("<BBBBBBBHB")
_SIMPLE: dict[type, bool] = {}
_STRINGS: dict[type, list[int]] = {}


def pack(msg: Message, codec: Any) -> bytes:
    """Frame ``msg`` with ``codec``'s system/component ids and next sequence number."""
    cls = type(msg)
    simple = _SIMPLE.get(cls)
    if simple is None:
        fmts = _field_formats(cls)
        simple = _SIMPLE[cls] = all(n == 1 for n in cls.lengths) and all(
            a == 0 or fmt.endswith("s") for a, fmt in zip(cls.array_lengths, fmts, strict=True)
        )
        _STRINGS[cls] = [i for i, f in enumerate(fmts) if f.endswith("s")]
    if not simple or codec.signing.sign_outgoing:
        buf = msg.pack(codec)
    else:
        values = [getattr(msg, f) for f in cls.ordered_fieldnames]
        for i in _STRINGS[cls]:
            if isinstance(values[i], str):
                values[i] = values[i].encode("ascii", "replace")
        payload = cls.unpacker.pack(*values).rstrip(b"\x00") or b"\x00"
        mid = cls.id
        head = _HEADER.pack(
            MAGIC_V2,
            len(payload),
            0,
            0,
            codec.seq,
            codec.srcSystem,
            codec.srcComponent,
            mid & 0xFFFF,
            mid >> 16,
        )
        body = head + payload
        crc = crc16.mcrf4xx(bytes([cls.crc_extra]), crc16.mcrf4xx(body[1:]))
        buf = body + crc.to_bytes(2, "little")
    codec.seq = (codec.seq + 1) % 256
    return buf


def _field_formats(cls: Any) -> list[str]:
    """The struct format of each wire field (``10s`` for a char[10])."""
    return re.findall(r"\d*[a-zA-Z?]", cls.unpacker.format.lstrip("<"))


# --- the fast decoder ---------------------------------------------------------------------------

# class, crc extra, payload size, field order, string fields
_Spec = tuple[Any, bytes, int, list[int], list[int]]
_SPECS: dict[int, _Spec | None] = {}


def _spec(msgid: int) -> _Spec | None:
    cls = mavlink2.mavlink_map.get(msgid)
    spec: _Spec | None = None
    if cls is not None and sum(cls.lengths) == len(cls.lengths):
        fmts = _field_formats(cls)
        order = list(cls.orders)
        strings = [i for i, o in enumerate(order) if fmts[o].endswith("s")]
        spec = (cls, bytes([cls.crc_extra]), cls.unpacker.size, order, strings)
    _SPECS[msgid] = spec
    return spec


def decode_frame(data: bytes) -> Message | None:
    """The message in ``data`` (exactly one unsigned MAVLink 2 frame), or None: use pymavlink."""
    mlen = data[1]
    if data[2] or len(data) != mlen + 12:
        return None
    msgid = data[7] | data[8] << 8 | data[9] << 16
    spec = _SPECS.get(msgid, False)
    if spec is False:
        spec = _spec(msgid)
    if spec is None:
        return None
    cls, extra, size, order, strings = spec  # type: ignore[misc]
    end = 10 + mlen
    crc = data[end] | data[end + 1] << 8
    if crc16.mcrf4xx(extra, crc16.mcrf4xx(data[1:end])) != crc:
        return None
    payload = data[10:end]
    if mlen < size:
        payload += bytes(size - mlen)
    elif mlen > size:
        payload = payload[:size]
    t = cls.unpacker.unpack(payload)
    args = [t[i] for i in order]
    for i in strings:
        args[i] = args[i].rstrip(b"\x00")
    m = cls(*args)
    buf = bytearray(data)
    m._msgbuf = buf
    m._payload = buf[6:-2]
    m._crc = crc
    m._header = mavlink2.MAVLink_header(msgid, 0, data[3], mlen, data[4], data[5], data[6])
    return m


# --- many PARAM_SETs of one value: one template, re-addressed per target ------------------------

_PARAM_SET = mavlink2.MAVLink_param_set_message
_PARAM_SET_EXTRA = bytes([_PARAM_SET.crc_extra])
# frame offsets: the sequence number, and the payload's target system and component (the payload,
# from offset 10, is param_value (float), target_system, target_component, param_id, param_type)
_SEQ_AT, _TARGET_SYSTEM_AT, _TARGET_COMPONENT_AT = 4, 14, 15
# payload bytes from here on (param_id, param_type) are the same for every target
_ADDRESSED_FROM = 6
_LINK_AND_TIMESTAMP = struct.Struct("<BQ")


@cache
def _crc_byte_tables(crc_len: int, offsets: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
    """For a CRC over ``crc_len`` bytes (MCRF4XX, the MAVLink CRC): what a byte ``b`` at each of
    ``offsets`` contributes, ``table[k][b]``. The CRC is affine in its input, so the CRC of a
    message is the CRC of the same message with those bytes zero, XOR the contribution of each
    (a CRC with a zero initial value of the byte followed by as many zeros as come after it)."""
    return tuple(
        tuple(crc16.mcrf4xx(bytes([b]) + bytes(crc_len - 1 - k), 0) for b in range(256))
        for k in offsets
    )


def pack_param_sets(
    codec: Any,
    targets: Sequence[tuple[int, int]],
    param_id: bytes,
    param_value: float,
    param_type: int,
    next_timestamp: Callable[[], int] | None = None,
) -> list[bytes]:
    """PARAM_SET(``param_id``, ``param_value``, ``param_type``) to each (target system, target
    component) of ``targets``, framed with ``codec``'s ids, one sequence number each from
    ``codec.seq`` on (advanced as :func:`pack` does), signed when ``codec`` signs: each frame
    byte-for-byte what ``codec.param_set_encode(...).pack(codec)`` gives in the same state. The
    signing timestamp of each frame is ``next_timestamp()`` (the link's signer), else the codec's
    own, advanced by one a frame as pymavlink does. Values pymavlink cannot pack raise as there
    (``struct.error``, ``OverflowError``)."""
    payload = _PARAM_SET.unpacker.pack(param_value, 0, 0, param_id, param_type)
    tail = payload[_ADDRESSED_FROM:].rstrip(b"\x00")
    if not tail:  # the targets themselves may be trailing zeros: a length per target
        return [
            _pack_param_set_generic(codec, t, param_id, param_value, param_type, next_timestamp)
            for t in targets
        ]
    payload = payload[:_ADDRESSED_FROM] + tail
    signing = codec.signing
    signed = bool(signing.sign_outgoing)
    mid = _PARAM_SET.id
    head = _HEADER.pack(
        MAGIC_V2,
        len(payload),
        IFLAG_SIGNED if signed else 0,
        0,
        0,
        codec.srcSystem,
        codec.srcComponent,
        mid & 0xFFFF,
        mid >> 16,
    )
    template = head + payload
    crc_len = len(template)  # every byte after the magic, and the CRC extra
    base = crc16.mcrf4xx(_PARAM_SET_EXTRA, crc16.mcrf4xx(template[1:]))
    seq_t, sys_t, comp_t = _crc_byte_tables(
        crc_len, (_SEQ_AT - 1, _TARGET_SYSTEM_AT - 1, _TARGET_COMPONENT_AT - 1)
    )
    frame = struct.Struct(f"<{_SEQ_AT}sB{_TARGET_SYSTEM_AT - _SEQ_AT - 1}sBB{len(tail)}sH")
    pre, mid_bytes = template[:_SEQ_AT], template[_SEQ_AT + 1 : _TARGET_SYSTEM_AT]
    seq = codec.seq
    out = []
    for target_system, target_component in targets:
        try:
            crc = base ^ seq_t[seq] ^ sys_t[target_system] ^ comp_t[target_component]
        except (IndexError, TypeError):  # as pymavlink's struct would say
            raise struct.error(
                f"PARAM_SET target ({target_system!r}, {target_component!r}): "
                "ubyte format requires 0 <= number <= 255"
            ) from None
        buf = frame.pack(pre, seq, mid_bytes, target_system, target_component, tail, crc)
        if signed:
            buf = _sign(codec, buf, next_timestamp)
        out.append(buf)
        seq = (seq + 1) % 256
    codec.seq = seq
    return out


def _sign(codec: Any, buf: bytes, next_timestamp: Callable[[], int] | None) -> bytes:
    """``buf`` with the signature block pymavlink's ``sign_packet`` appends."""
    signing = codec.signing
    if next_timestamp is not None:
        signing.timestamp = next_timestamp()
    buf += _LINK_AND_TIMESTAMP.pack(signing.link_id, signing.timestamp)[:7]
    signing.timestamp += 1
    return buf + hashlib.sha256(signing.secret_key + buf).digest()[:6]


def _pack_param_set_generic(
    codec: Any,
    target: tuple[int, int],
    param_id: bytes,
    param_value: float,
    param_type: int,
    next_timestamp: Callable[[], int] | None,
) -> bytes:
    """One PARAM_SET through pymavlink's encoder (payloads whose length depends on the target)."""
    if next_timestamp is not None and codec.signing.sign_outgoing:
        codec.signing.timestamp = next_timestamp()
    buf = codec.param_set_encode(target[0], target[1], param_id, param_value, param_type).pack(
        codec
    )
    codec.seq = (codec.seq + 1) % 256
    return buf
