"""The one writer of ``BENCHMARKS.md``: each benchmark owns a marked section of the file."""

from __future__ import annotations

import re
from pathlib import Path


def write_section(path: Path, text: str, section: str) -> None:
    """Replace (or append) the marked section ``section`` of the benchmarks file."""
    old = (
        path.read_text() if path.exists() else "# Benchmarks\n\nEach section is written by the command named in it.\n\n"
    )
    pattern = re.compile(rf"<!-- bench:{section}:start -->.*?<!-- bench:{section}:end -->\n?", re.S)
    new = pattern.sub(lambda _: text, old) if pattern.search(old) else old.rstrip("\n") + "\n\n" + text
    path.write_text(new)
