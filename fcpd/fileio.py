"""Writing a file whole or not at all, and a standard output whose reader has gone."""

from __future__ import annotations

import os
import sys
from pathlib import Path


def replace_atomically(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a ``.tmp`` beside it and a rename, so a reader
    finds the old file or the new one, never a part. A write that fails (a full disk)
    removes the ``.tmp`` and raises: until 2026-12-21 it stayed in the run folder, 0 bytes
    (a review)."""
    tmp = path.with_suffix(".tmp")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def stdout_gone() -> None:
    """After a BrokenPipeError (``fcpd ... | head``: the reader has what it wanted),
    point stdout at nothing, so the interpreter's own flush at exit does not fail
    again with a traceback."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
