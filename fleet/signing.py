"""MAVLink 2 message signing: the key, outgoing timestamps that never repeat, incoming checks.

Wire format (13 bytes after the CRC): link id (8 bit), timestamp (48 bit, 10 us units since
2015-01-01 UTC), then the first 48 bits of SHA-256(key + frame up to and including the timestamp).

Incoming frames are checked here, not by pymavlink: pymavlink records a stream's timestamp *before*
it compares the signature, so one forged frame with a far-future timestamp would lock the real
stream out. Here a stream's timestamp moves only on a good signature.

The key never appears in a repr, a log line or an error message.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z
TICKS_PER_S = 100_000  # 10 us units
ONE_MINUTE_TICKS = 60 * TICKS_PER_S
MSG_ID_RADIO_STATUS = mavlink2.MAVLINK_MSG_ID_RADIO_STATUS  # commonly allowed unsigned


class SigningKeyError(ValueError):
    """A signing key file that cannot be used (the message names the file, never the key)."""


class SigningKey:
    """A 32-byte MAVLink signing key. ``repr`` and ``str`` never show it."""

    __slots__ = ("_secret",)

    def __init__(self, secret: bytes):
        if len(secret) != 32:
            raise SigningKeyError(f"a MAVLink signing key has 32 bytes, not {len(secret)}")
        self._secret = bytes(secret)

    @property
    def secret(self) -> bytes:
        return self._secret

    def __repr__(self) -> str:
        return "SigningKey(<redacted>)"

    __str__ = __repr__

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> SigningKey:
        """Read a key file: 32 raw bytes, 64 hex digits, or base64 of 32 bytes."""
        p = Path(path)
        try:
            raw = p.read_bytes()
        except OSError as e:
            raise SigningKeyError(f"signing key file {p}: {e.strerror or e}") from None
        if len(raw) == 32:
            return cls(raw)
        text = raw.strip()
        if len(text) == 64:
            try:
                return cls(binascii.unhexlify(text))
            except (binascii.Error, ValueError):
                pass
        try:
            decoded = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError):
            decoded = b""
        if len(decoded) == 32:
            return cls(decoded)
        raise SigningKeyError(
            f"signing key file {p}: expected 32 raw bytes, 64 hex digits or base64 of 32 bytes "
            f"({len(raw)} bytes found)"
        )


def timestamp_now(wall: Callable[[], float] = time.time) -> int:
    """The current signing timestamp (10 us units since 2015-01-01 UTC)."""
    return int((wall() - SIGNING_EPOCH_UNIX_S) * TICKS_PER_S)


class TimestampStore:
    """The last outgoing signing timestamp, persisted so a restart never reuses one.

    Writes are atomic (temporary file, fsync, rename). On start the signer begins one minute past
    what was saved, which covers the timestamps used after the last save.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)

    def load(self) -> int | None:
        try:
            return int(self.path.read_text().strip())
        except (OSError, ValueError):
            return None

    def save(self, timestamp: int) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w") as f:
            f.write(f"{int(timestamp)}\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        try:
            fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass


class Signer:
    """Outgoing timestamps: strictly increasing, never behind the wall clock, persisted."""

    def __init__(
        self,
        key: SigningKey,
        store: TimestampStore | None = None,
        link_id: int = 0,
        wall: Callable[[], float] = time.time,
    ):
        self.key = key
        self.link_id = link_id & 0xFF
        self.store = store
        self._wall = wall
        saved = store.load() if store else None
        start = timestamp_now(wall)
        if saved is not None:
            start = max(start, saved + ONE_MINUTE_TICKS + 1)
        self._last = start - 1
        self._saved = saved

    def next_timestamp(self) -> int:
        ts = max(self._last + 1, timestamp_now(self._wall))
        self._last = ts
        return ts

    @property
    def last_timestamp(self) -> int:
        return self._last

    def persist(self) -> None:
        """Save the last timestamp used (call about once a minute and at shutdown)."""
        if self.store is not None and self._last != self._saved:
            self.store.save(self._last)
            self._saved = self._last


def sign_frame(frame_with_link_and_ts: bytes, key: SigningKey) -> bytes:
    """The 6-byte signature of a frame that already ends in link id + timestamp."""
    return hashlib.sha256(key.secret + frame_with_link_and_ts).digest()[:6]


@dataclass
class Verifier:
    """Checks incoming signed frames; keeps each stream's last good timestamp."""

    key: SigningKey
    local_timestamp: Callable[[], int]
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)

    def check(
        self,
        msgbuf: bytes | bytearray,
        src_system: int,
        src_component: int,
        signed: bool,
        msg_id: int,
    ) -> str | None:
        """``None`` to accept, else the reason for rejecting (RADIO_STATUS may come unsigned)."""
        if not signed:
            return None if msg_id == MSG_ID_RADIO_STATUS else "unsigned"
        link_id = msgbuf[-13]
        ts = int.from_bytes(msgbuf[-12:-6], "little")
        if hashlib.sha256(self.key.secret + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            return "bad signature"
        stream = (link_id, src_system, src_component)
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replayed (timestamp not newer than the stream's last)"
        elif ts + ONE_MINUTE_TICKS < self.local_timestamp():
            return "timestamp more than a minute old for a new stream"
        self.streams[stream] = ts
        return None
