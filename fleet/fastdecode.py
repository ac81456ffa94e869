"""A faster MAVLink 2 decoder for the hot receive path: one unsigned frame of a message without
arrays (char strings allowed), the fleet's telemetry.

The same message object pymavlink's ``MAVLink.decode`` builds (a test compares them field by
field, header and CRC included), in about half the time: the CRC in C (``fastcrc``, which
pymavlink uses too), one ``struct`` unpack, no per-field type tests. Anything else (signed
frames, arrays, unknown ids, a bad CRC) returns ``None`` and goes through pymavlink, which also
produces its usual error for it.
"""

from __future__ import annotations

from typing import Any

from fastcrc import crc16
from pymavlink.dialects.v20 import common as mavlink2

_Spec = tuple[Any, bytes, int, list[int], list[int]]  # class, crc extra, payload size, order, string fields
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


def _field_formats(cls: Any) -> list[str]:
    import re

    return re.findall(r"\d*[a-zA-Z?]", cls.unpacker.format.lstrip("<"))


def decode(data: bytes) -> Any | None:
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
