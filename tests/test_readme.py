"""The README's Python example runs as written, in a fresh process, and prints what it says."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_example() -> str:
    """The first ```python block under the README's "## Python API" heading."""
    text = README.read_text()
    section = text.split("\n## Python API\n", 1)
    assert len(section) == 2, "README.md has no '## Python API' section"
    block = re.search(r"^```python\n(.*?)^```$", section[1].split("\n## ", 1)[0], re.S | re.M)
    assert block, "the README's Python API section has no ```python block"
    return block.group(1)


def test_readme_python_example_runs(tmp_path):
    code = python_example()
    assert len(code.splitlines()) <= 20  # an entry point's example, not a program
    p = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert re.fullmatch(
        r"optimal: FGW at \(-?\d+\.\d\d, -?\d+\.\d\d, -?\d+\.\d\d\) m, \d+\.\d dBm", lines[0]
    ), lines
    faps = [
        x
        for x in lines
        if re.fullmatch(r"fap\d: MCS \d, margin [+-]\d+\.\d\d dB at the dispatched power", x)
    ]
    assert len(faps) == 3, lines
    assert all(float(x.split("margin ")[1].split()[0]) >= 0 for x in faps), (
        lines
    )  # every FAP served
    assert re.fullmatch(r"optimal within \d\.\de[+-]\d\d dB", lines[-1]), lines
