"""The decision log: one JSON line per plan (the snapshot it used, the result, timings, what each
UAV confirmed), written by a thread of its own so that a slow or full disk never stalls control.

Format (see docs/reliability.md): every line has ``"kind"`` (``"full"`` or ``"delta"``) and
``"seq"`` (its number in the file, from 0). A **full** line is the whole entry. A **delta** line
carries every top-level field that is not a dict whole, and the dict-valued fields (``snapshot``,
``excluded``, ``margins_db``, ``confirmed``, ...) under ``"delta"`` as a recursive difference from
the previous line: a key holds the new value (or, when both old and new are dicts, their
difference); ``"_removed"`` lists the keys that disappeared. A full line is written first in every
file, every ``full_every`` lines, whenever the set of vehicles or FAPs changed, and when the
difference would not be smaller. :func:`read_decisions` rebuilds full entries from either.

A line that follows lines the log had to drop carries ``"dropped_before": N``.

Failure handling: the lines are queued (a bounded buffer of ``buffer_lines``; when it is full the
oldest is dropped and counted) and written in order. A line is written whole with ``os.write``;
if that fails part-way (ENOSPC) the file is truncated back to the end of the last whole line, the
line stays at the head of the queue and is retried every ``retry_s`` until the disk takes it.
``fsync`` after every batch of lines written (a batch is what was queued when the writer woke).
Size rotation: beyond ``max_bytes`` the file becomes ``<path>.1`` (``.1`` -> ``.2`` ... up to
``keep``; the oldest is deleted) and a new file starts with a full line. Only regular files are
rotated (never a device such as ``/dev/null``).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import logging
import os
import stat
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

log = logging.getLogger("fgwp_mav.decision_log")

REMOVED = "_removed"


def dict_diff(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """What turns ``old`` into ``new``: changed keys (nested dicts as their own difference) and
    ``"_removed"``: the keys that are gone. Pure."""
    out: dict[str, Any] = {}
    for k, v in new.items():
        if k not in old:
            out[k] = v
        elif old[k] != v:
            out[k] = dict_diff(old[k], v) if isinstance(v, dict) and isinstance(old[k], dict) else v
    removed = [k for k in old if k not in new]
    if removed:
        out[REMOVED] = removed
    return out


def apply_diff(base: dict[str, Any], diff: dict[str, Any]) -> dict[str, Any]:
    """The inverse of :func:`dict_diff`: ``apply_diff(a, dict_diff(a, b)) == b``. Pure."""
    out = dict(base)
    for k, v in diff.items():
        if k == REMOVED:
            for r in v:
                out.pop(r, None)
        elif isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = apply_diff(out[k], v)
        else:
            out[k] = v
    return out


def encode_line(
    entry: dict[str, Any], previous: dict[str, Any] | None, seq: int, *, full: bool
) -> str:
    """One line (with its newline) for the JSON-normalised ``entry``: a full line, or a delta from
    ``previous``. Pure."""
    if full or previous is None:
        return json.dumps({"kind": "full", "seq": seq, **entry}, separators=(",", ":")) + "\n"
    head = {k: v for k, v in entry.items() if not isinstance(v, dict)}
    delta: dict[str, Any] = {}
    for k, v in entry.items():
        if isinstance(v, dict):
            old = previous.get(k)
            d = dict_diff(old, v) if isinstance(old, dict) else v
            if d or not isinstance(old, dict):
                delta[k] = d
    gone = [k for k, v in previous.items() if isinstance(v, dict) and k not in entry]
    if gone:
        delta[REMOVED] = gone
    line = {"kind": "delta", "seq": seq, **head, "delta": delta}
    return json.dumps(line, separators=(",", ":")) + "\n"


def decode_line(obj: dict[str, Any], previous: dict[str, Any] | None) -> dict[str, Any] | None:
    """The full entry of one parsed line (None: a delta without its base). Pure."""
    kind = obj.get("kind", "full")  # lines of an older daemon: every line whole
    body = {k: v for k, v in obj.items() if k not in ("kind", "seq")}
    if kind == "full":
        return body
    if previous is None:
        return None
    delta = body.pop("delta", {})
    out = {k: v for k, v in previous.items() if isinstance(v, dict)}  # the dict fields carry over
    for k in delta.get(REMOVED, ()):
        out.pop(k, None)
    for k, d in delta.items():
        if k == REMOVED:
            continue
        out[k] = (
            apply_diff(out[k], d) if isinstance(out.get(k), dict) and isinstance(d, dict) else d
        )
    out.update(body)
    return out


def read_decisions(path: str | Path, *, rotated: bool = False) -> Iterator[dict[str, Any]]:
    """Every decision of the log at ``path`` as a full entry (without ``kind``/``seq``), in order.
    ``rotated``: first the rotated files (``path.N`` ... ``path.1``), oldest first. A torn or
    unparsable line (not JSON, not UTF-8, not an object) is skipped, and so are delta lines until
    the next full one; each file's skipped lines are one warning naming the file, how many and the
    first one's line number."""
    p = Path(path)
    files = []
    if rotated:
        olds = sorted(
            (q for q in p.parent.glob(p.name + ".*") if q.suffix[1:].isdigit()),
            key=lambda q: int(q.suffix[1:]),
            reverse=True,
        )
        files.extend(olds)
    files.append(p)
    for f in files:
        previous: dict[str, Any] | None = None
        try:
            fh = open(f, encoding="utf-8", errors="replace")  # not UTF-8: not JSON, skipped
        except FileNotFoundError:
            continue
        skipped: dict[str, int] = {}
        first = 0
        with fh:
            for n, raw in enumerate(fh, 1):
                why = None
                e = None
                if not raw.endswith("\n"):
                    why = "torn last line"  # not written by this log
                else:
                    try:
                        obj = json.loads(raw)
                        e = decode_line(obj, previous)
                        if e is None:
                            why = "delta line without its full line"
                    except (json.JSONDecodeError, AttributeError, TypeError, ValueError):
                        why, previous = "not a decision-log line", None
                if why is not None:
                    skipped[why] = skipped.get(why, 0) + 1
                    first = first or n
                    continue
                previous = e
                yield e  # type: ignore[misc]
        if skipped:
            log.warning(
                "%s: %d line(s) skipped from line %d on (%s)",
                f,
                sum(skipped.values()),
                first,
                ", ".join(f"{k}: {v}" for k, v in skipped.items()),
            )


class DecisionLog:
    """Append decisions from the event loop; a writer thread puts them on disk (see the module)."""

    def __init__(
        self,
        path: str | Path | None,
        *,
        max_bytes: int = 64 << 20,
        keep: int = 5,
        full_every: int = 60,
        buffer_lines: int = 10_000,
        retry_s: float = 0.5,
        fsync: bool = True,
        on_alarm: Callable[[str], None] | None = None,
    ):
        self.path = Path(path) if path else None
        self.max_bytes = max_bytes
        self.keep = keep
        self.full_every = full_every
        self.buffer_lines = buffer_lines
        self.retry_s = retry_s
        self.fsync = fsync
        self.on_alarm = on_alarm
        self.lines = 0  # written (all files)
        self.errors = 0  # failed write attempts (fgwp_decision_log_errors_total)
        self.dropped = 0  # lines the full buffer had to drop
        self.rotations = 0
        self.last_error: str | None = None
        self._queue: deque[list[Any]] = deque()  # [entry, lines dropped just before it]
        self._cond = threading.Condition()
        self._closing = False
        self._busy = False
        self._failing = False
        self._fd: int | None = None
        self._size = 0
        self._seq = 0
        self._previous: dict[str, Any] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        if self.path is not None:
            self._open()
            self._thread = threading.Thread(target=self._run, name="decision-log", daemon=True)
            self._thread.start()

    # --- the event loop's side ---
    @property
    def held(self) -> int:
        """Lines queued and not yet on disk."""
        with self._cond:
            return len(self._queue) + int(self._busy)

    @property
    def failing(self) -> bool:
        return self._failing

    def submit(self, entry: dict[str, Any]) -> None:
        """Queue one decision (never blocks; the oldest is dropped when the buffer is full)."""
        if self.path is None:
            return
        norm = json.loads(json.dumps(entry, default=_default))
        with self._cond:
            item = [norm, 0]
            if len(self._queue) >= self.buffer_lines:  # drop the oldest not in the writer's hands
                i = 1 if len(self._queue) > 1 else 0
                gone = self._queue[i]
                del self._queue[i]
                self.dropped += 1
                (self._queue[i] if i < len(self._queue) else item)[1] += (
                    gone[1] + 1
                )  # said by the next line
            self._queue.append(item)
            self._cond.notify()

    async def write(self, entry: dict[str, Any]) -> None:
        """Queue one decision; returns at once (the writer thread writes it)."""
        if self._loop is None:
            with contextlib.suppress(RuntimeError):
                self._loop = asyncio.get_running_loop()
        self.submit(entry)

    def write_sync(self, entry: dict[str, Any], timeout_s: float = 5.0) -> bool:
        """Queue one decision and wait until it is on disk (or ``timeout_s``)."""
        self.submit(entry)
        return self.wait_written(timeout_s)

    def wait_written(self, timeout_s: float) -> bool:
        """Block until every queued line is on disk; False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    async def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait (off the event loop) until every queued line is on disk; False after
        ``timeout_s``."""
        return await asyncio.to_thread(self.wait_written, timeout_s)

    def close(self, timeout_s: float = 2.0) -> bool:
        """Write what is queued (up to ``timeout_s``) and stop the writer; True when nothing was
        lost. What could not be written is logged with its count."""
        if self.path is None or self._thread is None:
            return True
        ok = self.wait_written(timeout_s)
        with self._cond:
            self._closing = True
            lost = len(self._queue) + int(self._busy)
            self._cond.notify_all()
        self._thread.join(timeout_s + 1.0)
        if not ok:
            log.error(
                "decision log %s: %d line(s) not written at shutdown (%s); %d dropped before",
                self.path,
                lost,
                self.last_error,
                self.dropped,
            )
        elif self.dropped:
            log.warning(
                "decision log %s: %d line(s) were dropped while the disk refused them",
                self.path,
                self.dropped,
            )
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None
        return ok and not self.dropped

    # --- the writer thread ---
    def _open(self) -> None:
        assert self.path is not None
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        st = os.fstat(fd)
        self._regular = stat.S_ISREG(st.st_mode)
        self._size = st.st_size if self._regular else 0
        if self._regular and self._size:
            self._size = _cut_torn_tail(self.path, fd, self._size)
        self._fd = fd
        self._seq = 0
        self._previous = None  # a new file (or one of another run) starts with a full line

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if not self._queue:
                    return
                self._busy = True  # until the batch is fsynced
            wrote = failed = 0
            while True:
                with self._cond:
                    if not self._queue:
                        break
                    item = self._queue[0]
                    entry, dropped = item
                try:
                    self._write_one(entry, dropped)
                except OSError as e:
                    failed += 1
                    self._failed(e)
                    with self._cond:
                        if self._closing:
                            self._busy = False
                            self._cond.notify_all()
                            return
                        self._cond.wait(self.retry_s)
                    continue
                with self._cond:
                    if self._queue and self._queue[0] is item:
                        self._queue.popleft()
                    self.lines += 1
                wrote += 1
            if wrote and self.fsync and self._fd is not None:
                try:
                    os.fsync(self._fd)
                except OSError as e:
                    if e.errno != errno.EINVAL:  # a device without fsync (/dev/null)
                        self._failed(e)
            with self._cond:
                self._busy = False
                self._cond.notify_all()
            if wrote and self._failing:
                self._failing = False
                self._alarm(
                    f"decision log {self.path}: writing again after {failed} failed attempt(s) "
                    f"({self.dropped} line(s) dropped in all)"
                )

    def _write_one(self, entry: dict[str, Any], dropped: int) -> None:
        if (
            self._fd is None
        ):  # a rotation or a reopen failed: try again (an OSError is a failed write)
            self._open()
        assert self._fd is not None
        body = dict(entry)
        if dropped:
            body["dropped_before"] = dropped
        full = (
            self._previous is None
            or self._seq % self.full_every == 0
            or _keys(body.get("snapshot")) != _keys(self._previous.get("snapshot"))
            or body.get("faps") != self._previous.get("faps")
        )
        line = encode_line(body, self._previous, self._seq, full=full)
        if not full:
            whole = encode_line(body, None, self._seq, full=True)
            if len(whole) <= len(line):
                line = whole
        data = line.encode("utf-8")
        if self._regular and self._size and self._size + len(data) > self.max_bytes:
            self._rotate()
            line = encode_line(body, None, self._seq, full=True)
            data = line.encode("utf-8")
        view = memoryview(data)
        try:
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
        except OSError:
            if self._regular:
                with contextlib.suppress(OSError):
                    os.ftruncate(self._fd, self._size)  # never a torn line
            raise
        self._size += len(data)
        self._seq += 1
        self._previous = body

    def _rotate(self) -> None:
        assert self.path is not None and self._fd is not None
        os.close(self._fd)
        self._fd = None
        try:
            p = str(self.path)
            if self.keep == 0:
                os.unlink(p)
            else:
                with contextlib.suppress(OSError):
                    os.unlink(f"{p}.{self.keep}")
                for i in range(self.keep - 1, 0, -1):
                    if os.path.exists(f"{p}.{i}"):
                        os.replace(f"{p}.{i}", f"{p}.{i + 1}")
                os.replace(p, f"{p}.1")
        finally:
            self._open()
        self.rotations += 1

    def _failed(self, e: OSError) -> None:
        self.errors += 1
        self.last_error = f"{e.strerror or e} (errno {e.errno})"
        if self._fd is None:
            with contextlib.suppress(OSError):
                self._open()
        if not self._failing:
            self._failing = True
            self._alarm(
                f"decision log {self.path}: write failed: {self.last_error}; "
                f"lines held (up to {self.buffer_lines}), control goes on"
            )

    def _alarm(self, text: str) -> None:
        """To ``on_alarm`` (on the event loop that wrote, if any), else to the log."""
        if self.on_alarm is None:
            log.warning("%s", text)
            return
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.on_alarm, text)
                return
        self.on_alarm(text)


def _keys(d: Any) -> Any:
    return sorted(d) if isinstance(d, dict) else None


def _cut_torn_tail(path: Path, fd: int, size: int) -> int:
    """Truncate a file that does not end in a newline back to its last one (a line torn by a crash
    of an older writer); the new size."""
    with open(path, "rb") as f:
        back = min(size, 1 << 20)
        f.seek(size - back)
        tail = f.read(back)
    if tail.endswith(b"\n"):
        return size
    cut = tail.rfind(b"\n")
    new = size - back + cut + 1 if cut >= 0 else (0 if back == size else size)
    if new != size:
        log.warning("decision log %s: cut a torn last line (%d bytes)", path, size - new)
        os.ftruncate(fd, new)
    return new


def _default(o: Any) -> Any:
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    if hasattr(o, "__dataclass_fields__"):
        from dataclasses import asdict

        return asdict(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    return str(o)
