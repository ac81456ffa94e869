"""The decision log: one JSON line per plan (the snapshot it used, the result, timings, what each
UAV confirmed), flushed and fsynced so a crash never loses a decision that was acted on."""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path
from typing import Any


class DecisionLog:
    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path else None
        self._f = open(self.path, "a", encoding="utf-8") if self.path else None
        self._lock = asyncio.Lock()
        self.lines = 0

    def write_sync(self, entry: dict[str, Any]) -> None:
        if self._f is None:
            return
        self._f.write(json.dumps(entry, separators=(",", ":"), default=_default) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())
        self.lines += 1

    async def write(self, entry: dict[str, Any]) -> None:
        """Append one line; the fsync runs off the event loop."""
        async with self._lock:
            await asyncio.to_thread(self.write_sync, entry)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def _default(o: Any) -> Any:
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    if hasattr(o, "__dataclass_fields__"):
        from dataclasses import asdict

        return asdict(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    return str(o)
