"""Packing whole MAVLink frames into datagrams (pure): the forward path sends a burst of frames as
a few datagrams instead of one per frame, and every MAVLink reader parses such datagrams."""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Sequence
from itertools import accumulate


def pack_datagrams(frames: Sequence[bytes | bytearray], max_bytes: int) -> list[bytes]:
    """``frames`` concatenated, in order and unchanged, into datagrams of at most ``max_bytes``
    each, cut only between frames (a frame longer than ``max_bytes`` goes alone). The copying and
    the cut points are computed in C (``b"".join``, ``accumulate``, ``bisect``): per datagram, not
    per frame, Python work."""
    if not frames:
        return []
    blob = b"".join(frames)
    if len(blob) <= max_bytes:
        return [blob]
    ends = list(accumulate(map(len, frames)))
    out: list[bytes] = []
    i, start = 0, 0
    n = len(ends)
    while i < n:
        j = bisect_right(ends, start + max_bytes, i)
        if j == i:  # one frame larger than a datagram: alone
            j = i + 1
        end = ends[j - 1]
        out.append(blob[start:end])
        i, start = j, end
    return out
