"""BENCHMARKS.md's generated sections: each benchmark writes its own section between
markers and leaves the rest of the file, the hand-written analysis included, as it was."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS_MD = ROOT / "BENCHMARKS.md"


def write_section(name: str, title: str, body: str,
                  path: Path = BENCHMARKS_MD) -> None:
    """Put ``## title`` and ``body`` into ``path`` between the markers
    ``<!-- section:name -->`` and ``<!-- /section:name -->``: in place when the markers are
    there, else appended at the end (a new file starts with its title). The file is
    replaced whole, so an interrupted write leaves the previous one."""
    text = path.read_text(encoding="utf-8") if path.exists() else "# Benchmarks\n"
    start, end = f"<!-- section:{name} -->", f"<!-- /section:{name} -->"
    block = f"{start}\n## {title}\n\n{body}\n{end}"
    if start in text and end in text:
        text = text[: text.index(start)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
