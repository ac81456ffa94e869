"""Files that hold secrets (the MAVLink signing key, the web page's token): refused at start-up
when anyone else on the machine can read them."""

from __future__ import annotations

import stat
from pathlib import Path


def private_file_problem(path: str | Path, key: str) -> str | None:
    """None if ``path`` is a file only its owner (and group) can read; else one line naming the
    config ``key``, the file and what to do."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except OSError as e:
        return f"{key}: {p}: {e.strerror or e}"
    if not stat.S_ISREG(mode):
        return f"{key}: {p}: not a regular file"
    if mode & stat.S_IROTH:
        return f"{key}: {p} is world-readable (mode {stat.S_IMODE(mode):o}); run: chmod o-rwx {p}"
    return None


def read_token(path: str | Path) -> str:
    """The token in ``path`` (surrounding whitespace stripped)."""
    return Path(path).read_text(encoding="utf-8").strip()
