"""Recording the fleet's raw MAVLink traffic as ``.tlog`` files (the format QGroundControl,
MAVProxy and pymavlink read): each record is an 8-byte big-endian UNIX timestamp in microseconds
followed by one raw MAVLink frame, exactly as it was received or sent.

* One file per run (per flight with ``mode = "while_armed"``), named by its start time in UTC
  (``2026-12-15T12-30-00Z.tlog``, sortable); a new file when one reaches ``max_mb``; at most
  ``keep`` of our files in the directory (the oldest are deleted).
* Off the event loop: with ``mode = "always"`` the link's taps (:attr:`fleet.link.MavLink.rx_tap`,
  ``tx_tap``) append each datagram received and each frame sent, after its time, to one deque (two
  appends, no observer call, no tuple: nothing for the garbage collector to track); with
  ``while_armed`` a frame observer appends ``(t, bytes)`` behind the arming gate. Nothing waits: the
  writer bounds what it takes (beyond ``queue_max_frames`` the oldest are counted as dropped). A
  writer thread turns each batch into whole records (:func:`encode_datagrams`: vectorised, one
  ``b"".join`` per batch) and writes it with one ``write`` at least every ``flush_period_s``, so a
  SIGKILL loses at most that much and leaves a file of whole records. All the frames of one
  datagram arrived at the same instant: they share its timestamp.
* Below ``min_free_mb`` of free disk space recording stops (alarm, records counted as dropped)
  and resumes by itself when space returns.

Nothing here raises into the receive path: write errors are counted, logged and alarmed, and the
writer tries again with a new file at the next batch.
"""

from __future__ import annotations

import collections
import logging
import os
import re
import shutil
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from itertools import repeat, starmap
from operator import itemgetter
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

if TYPE_CHECKING:
    from .link import MavLink
    from .registry import Registry

log = logging.getLogger("fleet.tlog")

MAVLINK2_MAGIC = mavlink2.PROTOCOL_MARKER_V2
MAVLINK1_MAGIC = mavlink2.PROTOCOL_MARKER_V1
MAVLINK2_SIGNED_FLAG = mavlink2.MAVLINK_IFLAG_SIGNED
_TS = struct.Struct(">Q")
NAME_RE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d-\d\d-\d\dZ(_\d+)?\.tlog$")

Alarm = Callable[[str], None]


@dataclass(frozen=True)
class TlogConfig:
    """Where and how to record (units in the names)."""

    dir: Path
    max_mb: float = 100.0
    keep: int = 20
    min_free_mb: float = 200.0
    mode: Literal["always", "while_armed"] = "always"
    queue_max_frames: int = 100_000
    flush_period_s: float = 0.25
    fsync_period_s: float = 1.0


# --- pure functions ----------------------------------------------------------------------------


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """The whole MAVLink 1/2 frames in one datagram, by their framing (no CRC check), and the
    number of bytes that belong to none (junk, or a frame cut short)."""
    n = len(data)
    if (
        n >= 12
        and data[0] == MAVLINK2_MAGIC
        and n == data[1] + (25 if data[2] & MAVLINK2_SIGNED_FLAG else 12)
    ):
        return [bytes(data)], 0  # the usual datagram: exactly one MAVLink 2 frame
    frames: list[bytes] = []
    i = junk = 0
    while i < n:
        magic = data[i]
        if magic == MAVLINK2_MAGIC and i + 3 <= n:
            size = data[i + 1] + (25 if data[i + 2] & MAVLINK2_SIGNED_FLAG else 12)
        elif magic == MAVLINK1_MAGIC and i + 2 <= n:
            size = data[i + 1] + 8
        else:
            i += 1
            junk += 1
            continue
        if i + size > n:  # cut short: the rest is junk
            junk += n - i
            break
        frames.append(bytes(data[i : i + size]))
        i += size
    return frames, junk


def encode_records(items: list[tuple[float, bytes]], last_us: int = 0) -> tuple[bytes, int, int]:
    """``(t_s, frame)`` items as tlog records: (the bytes, the record count, the last timestamp in
    µs). Timestamps never go backwards (a stepped wall clock is clamped to the previous one)."""
    out = bytearray()
    count = 0
    for t, frame in items:
        us = max(int(t * 1e6), last_us)
        last_us = us
        out += _TS.pack(us)
        out += frame
        count += 1
    return bytes(out), count, last_us


def encode_datagrams(
    times_s: Sequence[float], datagrams: Sequence[bytes], last_us: int = 0, offset_s: float = 0.0
) -> tuple[bytes, int, int, int]:
    """Datagrams (or frames) received or sent at ``times_s`` as tlog records, one per whole frame
    (after :func:`split_frames`), every frame of a datagram stamped with the datagram's time:
    (the bytes, the record count, the last µs timestamp, junk bytes). ``offset_s`` is added to
    every time (the link's clock to UNIX time); timestamps never go backwards (not before
    ``last_us`` either: a stepped clock is clamped to the previous one).

    Vectorised for the usual batch (every datagram exactly one MAVLink 2 frame): the timestamps,
    the framing check and the interleaving are done in numpy and C (``b"".join``): no Python code
    runs per record (0.2-0.3 µs of CPU each); other datagrams are split in Python."""
    n = len(times_s)
    if not n:
        return b"", 0, last_us, 0
    us = ((np.fromiter(times_s, np.float64, n) + offset_s) * 1e6).astype(np.int64)  # truncated
    if us[0] < last_us:
        us[0] = last_us
    np.maximum.accumulate(us, out=us)
    lengths = np.fromiter(map(len, datagrams), np.int64, n)
    single = lengths >= 12
    if single.any():  # the header of each (lengths >= 12: those three bytes are inside the blob)
        blob = np.frombuffer(b"".join(datagrams), np.uint8)
        starts = np.where(single, np.cumsum(lengths) - lengths, 0)
        size = blob[starts + 1] + np.where(blob[starts + 2] & MAVLINK2_SIGNED_FLAG, 25, 12)
        single &= (blob[starts] == MAVLINK2_MAGIC) & (lengths == size)
    stamps = us.astype(">u8").view("V8").tolist()  # 8-byte big-endian bytes, one per datagram
    parts: list[bytes] = [b""] * (2 * n)
    parts[0::2] = stamps
    parts[1::2] = datagrams
    count, junk = n, 0
    if not single.all():
        for i in np.flatnonzero(~single).tolist():
            frames, j = split_frames(datagrams[i])
            junk += j
            count += len(frames) - 1
            if frames:  # stamp, frame, stamp, frame ...
                parts[2 * i + 1] = stamps[i].join(frames)
            else:
                parts[2 * i] = parts[2 * i + 1] = b""
    return b"".join(parts), count, int(us[-1]), junk


def record_end(blob: bytes, pos: int) -> int:
    """Where the tlog record that starts at ``pos`` of ``blob`` (our own encoding) ends."""
    j = pos + 8
    if blob[j] == MAVLINK2_MAGIC:
        return j + blob[j + 1] + (25 if blob[j + 2] & MAVLINK2_SIGNED_FLAG else 12)
    return j + blob[j + 1] + 8


def record_cut(blob: bytes, pos: int, room: int) -> tuple[int, int]:
    """The end of the whole records from ``pos`` that fit in ``room`` bytes, and their number."""
    end = pos
    n = 0
    while end < len(blob):
        e = record_end(blob, end)
        if e - pos > room:
            break
        end, n = e, n + 1
    return end, n


def count_records(blob: bytes, pos: int) -> int:
    """The records of ``blob`` from ``pos`` on."""
    return record_cut(blob, pos, len(blob))[1]


def file_name(t_s: float) -> str:
    """``2026-12-15T12-30-00Z.tlog`` for a UNIX time."""
    return datetime.fromtimestamp(t_s, UTC).strftime("%Y-%m-%dT%H-%M-%SZ") + ".tlog"


def read_records(
    path: str | os.PathLike[str], on_cut: Callable[[int, int], None] | None = None
) -> Iterator[tuple[int, bytes]]:
    """Every ``(t_us, frame)`` of a tlog written here (one whole frame per record). A record cut
    short at the end of the file (a crash mid-write elsewhere) ends the iteration, with a warning
    naming the file and the byte it starts at, and ``on_cut(that byte, the bytes left)``."""
    data = Path(path).read_bytes()
    i, n = 0, len(data)
    while i + 8 < n:
        (us,) = _TS.unpack_from(data, i)
        j = i + 8
        magic = data[j]
        if magic not in (MAVLINK1_MAGIC, MAVLINK2_MAGIC):
            raise ValueError(f"{path}: no MAVLink frame at byte {j}")
        if j + 3 > n:
            break
        size = data[j + 1] + (
            8 if magic == MAVLINK1_MAGIC else 25 if data[j + 2] & MAVLINK2_SIGNED_FLAG else 12
        )
        if j + size > n:
            break
        yield us, data[j : j + size]
        i = j + size
    if i < n:
        log.warning(
            "%s: the last record, at byte %d, is cut short (%d bytes of it in the file): ignored",
            path,
            i,
            n - i,
        )
        if on_cut is not None:
            on_cut(i, n - i)


def free_bytes(path: Path) -> int:
    """Free disk space where ``path`` lives or will live (the default seam)."""
    p = path.absolute()
    while not p.exists() and p.parent != p:
        p = p.parent
    return shutil.disk_usage(p).free


# --- the recorder ------------------------------------------------------------------------------


class TlogRecorder:
    """Feed it with :meth:`observe` (a :class:`fleet.link.MavLink` frame observer); it writes on
    its own thread. :meth:`start` / :meth:`stop` (blocking: call ``stop`` off the event loop)."""

    def __init__(
        self,
        config: TlogConfig,
        *,
        alarm: Alarm | None = None,
        free_bytes_fn: Callable[[Path], int] = free_bytes,
        wall_clock: Callable[[], float] = time.time,
    ):
        self.config = config
        self.alarm_fn = alarm
        self.free_bytes_fn = free_bytes_fn
        self.wall_clock = wall_clock
        self.counters: Counter = (
            Counter()
        )  # records, bytes, dropped_queue_full, dropped_low_disk, junk_bytes, errors, files
        self.current_path: Path | None = None
        self.low_disk = False
        self.gate_open = config.mode == "always"
        self._armed_systems: set[int] = set()
        self._last_unrecorded: tuple[float, bytes] | None = None
        self._queue: collections.deque[Any] = collections.deque()
        # the link's taps append here: time (s, the link's clock), bytes, time, bytes ...
        self._tap: collections.deque[float | bytes] = collections.deque()
        self._tap_offset_s = 0.0  # wall clock - the link's clock, taken when attached
        self._max = config.queue_max_frames
        self._wake = threading.Event()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._file: Any = None
        self._file_bytes = 0
        self._last_us = 0
        self._last_fsync_s = 0.0
        self._error_alarmed = False
        self._detach: list[Callable[[], None]] = []

    # --- receive path (event loop): only appends ---
    def observe(self, direction: str, data: bytes, t_s: float) -> None:
        """A frame observer: queue ``data`` for the writer. Never blocks, never raises."""
        if not self.gate_open:
            self._last_unrecorded = (t_s, data)  # an arming heartbeat opens the gate: it is kept
            return
        if len(self._queue) >= self._max:
            self.counters["dropped_queue_full"] += 1
            return
        self._queue.append((t_s, data))

    # --- arming gate (while_armed) ---
    def on_heartbeat(self, system_id: int, armed: bool) -> None:
        """Track which systems report armed; with ``while_armed`` the gate follows "any armed".
        A disarm ends the flight's file (the next arming starts a new one)."""
        if armed:
            self._armed_systems.add(system_id)
        else:
            self._armed_systems.discard(system_id)
        if self.config.mode != "while_armed":
            return
        now_open = bool(self._armed_systems)
        if now_open != self.gate_open:
            self.gate_open = now_open
            if now_open and self._last_unrecorded is not None:
                self._queue.append(self._last_unrecorded)  # the datagram that carried the arming
            self._last_unrecorded = None
            log.info(
                "tlog: %s",
                "a vehicle armed: recording" if now_open else "all disarmed: file closed",
            )
            if not now_open:
                self._queue.append(None)  # end of flight: the writer closes the file

    def attach(self, link: MavLink, registry: Registry) -> None:
        """Record ``link``'s frames: with ``always`` through its taps (every datagram received over
        a fleet link, every frame sent to the fleet once however many routes it took); with
        ``while_armed`` through a frame observer behind the gate, following ``registry``'s armed
        state. A forward endpoint's traffic is not recorded: it carries copies of fleet frames,
        and what comes back from it is recorded as sent to the fleet."""
        if self.config.mode == "always":
            self._tap_offset_s = self.wall_clock() - link.clock()  # the writer adds it
            link.rx_tap_skip = frozenset(n for n, i in link.links.items() if i.forward)
            link.rx_tap = link.tx_tap = self._tap

            def untap() -> None:
                link.rx_tap = link.tx_tap = None

            self._detach.append(untap)
            return
        last_tx: list[bytes | None] = [None]

        def on_raw(direction: str, data: bytes, link_name: str, t_s: float) -> None:
            info = link.links.get(link_name)
            if info is not None and info.forward:
                return  # copies of fleet frames; what comes back is recorded as sent to the fleet
            if direction == "tx":
                if data is last_tx[0]:
                    return  # one frame sent over several routes: one record
                last_tx[0] = data
            self.observe(direction, data, time.time())

        link.raw_observers.append(on_raw)
        self._detach.append(lambda: link.raw_observers.remove(on_raw))

        def on_hb(m: Any, addr: Any, now: float) -> None:
            v = registry.vehicle(m.get_srcSystem())
            if v is not None and v.autopilot_component == m.get_srcComponent():
                self.on_heartbeat(v.system_id, v.armed)

        self._detach.append(link.subscribe(on_hb, ["HEARTBEAT"]))

    # --- lifecycle ---
    def start(self) -> TlogRecorder:
        self._thread = threading.Thread(target=self._run, name="tlog-writer", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Detach, write what is queued, close the file (blocking; run it off the event loop)."""
        for undo in self._detach:
            try:
                undo()
            except ValueError:
                pass
        self._detach.clear()
        self._stopping = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("tlog: the writer did not finish in %.1f s", timeout_s)
            self._thread = None

    @property
    def recording(self) -> bool:
        return self.gate_open and not self.low_disk

    # --- writer thread ---
    def _alarm(self, text: str) -> None:
        log.warning("tlog: %s", text)
        if self.alarm_fn is not None:
            try:
                self.alarm_fn(text)
            except Exception:  # e.g. the event loop already closed
                log.debug("tlog alarm not delivered: %s", text)

    def _run(self) -> None:
        period = self.config.flush_period_s
        while True:
            self._wake.wait(period)
            stopping = self._stopping
            try:
                self._write_batch()
            except Exception:  # a bug here must not kill recording silently
                self.counters["errors"] += 1
                log.exception("tlog writer failed")
            if stopping:
                break
        self._close()

    def _drain(self) -> tuple[list[Any], list[Any]]:
        """What the observer queued (``(t, bytes)`` items and end-of-flight ``None`` markers), and
        the taps' flat ``[t, bytes, t, bytes, ...]`` (whole pairs only; beyond
        ``queue_max_frames`` pairs the oldest are dropped and counted: the writer fell behind)."""
        q = self._queue
        pop = q.popleft
        items = [pop() for _ in range(len(q))]
        tap = self._tap
        n = len(tap) // 2  # the loop may be between a pair's two appends: whole pairs only
        if n > self._max:
            for _ in range(2 * (n - self._max)):
                tap.popleft()
            self.counters["dropped_queue_full"] += n - self._max
            n = self._max
        flat = list(starmap(tap.popleft, repeat((), 2 * n)))  # popped in C, oldest first
        return items, flat

    def _write_batch(self) -> None:
        items, flat = self._drain()
        if flat and items:  # tapped and observed at once (a recorder also fed by hand): by time
            pairs = [it for it in items if it is not None]
            pairs += zip(flat[0::2], flat[1::2], strict=True)
            pairs.sort(key=itemgetter(0))
            self._write_items([t for t, _ in pairs], [d for _, d in pairs])
        elif flat:  # the usual batch (mode "always"): the taps only, already in time order
            self._write_items(flat[0::2], flat[1::2])
        else:  # the observer's, in the order observed, split at the end-of-flight markers
            start = 0
            for k, it in enumerate([*items, None]):
                if it is None:  # an end-of-flight marker (or the end of the batch)
                    segment = items[start:k]
                    self._write_items([t for t, _ in segment], [d for _, d in segment])
                    start = k + 1
                    if k < len(items):
                        self._close()
        if (
            self._file is not None
            and self.wall_clock() - self._last_fsync_s >= self.config.fsync_period_s
        ):
            self._fsync()

    def _write_items(self, times_s: Sequence[float], datagrams: Sequence[bytes]) -> None:
        """Write ``datagrams``, received or sent at ``times_s``, as records (in that order),
        rotating files as they fill."""
        if not times_s:
            return
        blob, count, last_us, junk = encode_datagrams(
            times_s, datagrams, self._last_us, self._tap_offset_s
        )
        if junk:
            self.counters["junk_bytes"] += junk
        if not self._space_for(len(blob)):
            self.counters["dropped_low_disk"] += count
            return
        self._last_us = last_us
        max_bytes = int(self.config.max_mb * 1e6)
        pos = 0
        while pos < len(blob):
            room = max_bytes - self._file_bytes if self._file is not None else max_bytes
            if pos == 0 and len(blob) <= room:
                end, n = len(blob), count  # the usual batch: it fits
            else:
                end, n = record_cut(blob, pos, room)
            if (
                n == 0
            ):  # not even one record fits: rotate (a record bigger than a file gets one alone)
                if self._file is not None and self._file_bytes:
                    self._close()
                    continue
                end, n = record_end(blob, pos), 1
            if not self._write_chunk(blob[pos:end], n):
                self.counters["dropped_error"] += count_records(blob, end)
                return
            pos = end
            if pos < len(blob):
                self._close()  # rotation within the batch

    def _write_chunk(self, chunk: bytes, records: int) -> bool:
        """Write whole records to the current file (opened here if needed); False on an error."""
        try:
            if self._file is None:
                self._open(_TS.unpack_from(chunk, 0)[0] / 1e6)
            self._file.write(chunk)  # one write of whole records (unbuffered file)
        except OSError as e:
            if not self._error_alarmed:  # the alarm first: whoever sees the count sees the alarm
                self._error_alarmed = True
                self._alarm(
                    f"cannot write {self.current_path or self.config.dir}: {e.strerror or e}; "
                    "retrying with a new file"
                )
            self.counters["errors"] += 1
            self.counters["dropped_error"] += records
            self._close(quiet=True)
            return False
        if self._error_alarmed:
            self._error_alarmed = False
            self._alarm(f"writing again to {self.current_path}")
        self._file_bytes += len(chunk)
        self.counters["records"] += records
        self.counters["bytes"] += len(chunk)
        return True

    def _space_for(self, nbytes: int) -> bool:
        try:
            free = self.free_bytes_fn(self.config.dir)
        except OSError as e:
            free = 0
            log.debug("tlog: free space of %s unknown: %s", self.config.dir, e)
        low = free - nbytes < self.config.min_free_mb * 1e6
        if low and not self.low_disk:
            self.low_disk = True
            self._alarm(
                f"recording stopped: {free / 1e6:.0f} MB free in {self.config.dir}, "
                f"below log.tlog_min_free_mb = {self.config.min_free_mb:g}"
            )
        elif not low and self.low_disk:
            self.low_disk = False
            self._alarm(f"recording resumed: {free / 1e6:.0f} MB free in {self.config.dir}")
        return not low

    def _open(self, t_s: float) -> None:
        d = self.config.dir
        d.mkdir(parents=True, exist_ok=True)
        name = file_name(t_s)
        path, k = d / name, 0
        while path.exists():
            k += 1
            path = d / name.replace(".tlog", f"_{k:02d}.tlog")
        self._file = open(path, "xb", buffering=0)
        self.current_path = path
        self._file_bytes = 0
        self._last_fsync_s = self.wall_clock()
        self.counters["files"] += 1
        log.info("tlog: recording to %s", path)
        self._prune()

    def _prune(self) -> None:
        """Keep at most ``keep`` of our files (by name: oldest first); never the current one."""
        try:
            ours = sorted(
                p
                for p in self.config.dir.iterdir()
                if NAME_RE.match(p.name) and p != self.current_path
            )
        except OSError as e:
            self.counters["errors"] += 1
            log.warning("tlog: cannot list %s: %s", self.config.dir, e.strerror or e)
            return
        extra = len(ours) + 1 - self.config.keep
        for p in ours[: max(extra, 0)]:
            try:
                p.unlink()
                self.counters["files_deleted"] += 1
            except OSError as e:
                self.counters["errors"] += 1
                log.warning("tlog: cannot delete %s: %s", p, e.strerror or e)

    def _fsync(self) -> None:
        try:
            os.fsync(self._file.fileno())
        except OSError as e:
            self.counters["errors"] += 1
            log.warning("tlog: fsync of %s failed: %s", self.current_path, e.strerror or e)
        self._last_fsync_s = self.wall_clock()

    def _close(self, quiet: bool = False) -> None:
        f, self._file = self._file, None
        if f is None:
            return
        try:
            if not quiet:
                os.fsync(f.fileno())
            f.close()
        except OSError as e:
            self.counters["errors"] += 1
            log.warning("tlog: closing %s failed: %s", self.current_path, e.strerror or e)


def metrics_lines(rec: TlogRecorder) -> list[str]:
    """Prometheus text lines of a recorder's counters (names kept stable for the exporter)."""
    c = rec.counters
    lines = [
        "# TYPE fgwp_tlog_records_total counter",
        f"fgwp_tlog_records_total {c['records']}",
        "# TYPE fgwp_tlog_bytes_total counter",
        f"fgwp_tlog_bytes_total {c['bytes']}",
        "# TYPE fgwp_tlog_dropped_total counter",
    ]
    for reason in ("queue_full", "low_disk", "error"):
        lines.append(f'fgwp_tlog_dropped_total{{reason="{reason}"}} {c["dropped_" + reason]}')
    lines += [
        "# TYPE fgwp_tlog_errors_total counter",
        f"fgwp_tlog_errors_total {c['errors']}",
        "# TYPE fgwp_tlog_recording gauge",
        f"fgwp_tlog_recording {int(rec.recording)}",
    ]
    return lines
