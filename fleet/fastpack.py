"""A faster MAVLink 2 framer for the hot, unsigned paths (simulated telemetry, setpoint streams).

Byte-for-byte what pymavlink's ``msg.pack(codec)`` produces for messages without array fields
(a test checks this against pymavlink), in about a third of the time: one ``struct`` call for
the payload, one for the header, the CRC in C (``fastcrc``, which pymavlink itself uses). Signed
codecs and messages with arrays go through pymavlink. Advances ``codec.seq`` like ``send`` does.
"""

from __future__ import annotations

import struct
from typing import Any

from fastcrc import crc16

_HEADER = struct.Struct("<BBBBBBBHB")
_SIMPLE: dict[type, bool] = {}
_STRINGS: dict[type, list[int]] = {}


def pack(msg: Any, codec: Any) -> bytes:
    """Frame ``msg`` with ``codec``'s system/component ids and next sequence number."""
    cls = type(msg)
    simple = _SIMPLE.get(cls)
    if simple is None:
        fmts = _formats(cls)
        simple = _SIMPLE[cls] = all(n == 1 for n in cls.lengths) and all(
            a == 0 or fmt.endswith("s") for a, fmt in zip(cls.array_lengths, fmts))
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
        head = _HEADER.pack(0xFD, len(payload), 0, 0, codec.seq, codec.srcSystem, codec.srcComponent,
                            mid & 0xFFFF, mid >> 16)
        body = head + payload
        crc = crc16.mcrf4xx(bytes([cls.crc_extra]), crc16.mcrf4xx(body[1:]))
        buf = body + crc.to_bytes(2, "little")
    codec.seq = (codec.seq + 1) % 256
    return buf


def _formats(cls: type) -> list[str]:
    """The struct format of each wire field (``10s`` for a char[10])."""
    import re

    return re.findall(r"\d*[a-zA-Z?]", cls.unpacker.format.lstrip("<"))
