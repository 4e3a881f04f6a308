"""A run's folder: the config used, one JSON line per window, the summary, and the
recorded force traces (``traces/``, see :mod:`fcpd.trace`) and report (``report/``).

Each window is appended and flushed as it finishes, so an interrupted run keeps every
window it completed.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

from fcpd import jsonsafe
from fcpd.config import FcpdConfig, dump_config
from fcpd.fileio import replace_atomically
from fcpd.loop.window import WindowRecord
from fcpd.statedir import state_dir


def default_runs_dir() -> Path:
    """``$XDG_STATE_HOME/fcpd/runs``, i.e. ``~/.local/state/fcpd/runs`` by default."""
    return state_dir() / "runs"


class RunFolderCreateError(Exception):
    """A run folder could not be made under its parent (a file in the way, no permission,
    a read-only file system); the message names the parent and the OS's reason."""


class RunFolder:
    """Writes one run's records. Methods do blocking file I/O: call them off the event loop
    (``asyncio.to_thread``) when real time matters."""

    def __init__(self, root: Path, label: str) -> None:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        base = root / f"{stamp}-{label}"
        path, k = base, 1
        while path.exists():
            k += 1
            path = base.with_name(f"{base.name}-{k}")
        path.mkdir(parents=True)
        self.path = path
        self.windows_path = path / "windows.jsonl"
        self.summary_path = path / "summary.json"
        # When set, its value is subtracted from each window's t_start_s and t_end_s: on
        # real time the loop's clock is perf_counter, whose seconds mean nothing to a
        # reader, so a simulation records seconds into the print as virtual time does.
        self.time_origin_s: Callable[[], float] | None = None

    def remove_if_unused(self) -> bool:
        """Remove the folder if it holds nothing but ``config.toml`` (a start that ended
        before the print ran), so it is not read as a killed run; True if removed."""
        entries = {p.name for p in self.path.iterdir()}
        if not entries <= {"config.toml"}:
            return False
        (self.path / "config.toml").unlink(missing_ok=True)
        self.path.rmdir()
        return True

    def write_config(self, cfg: FcpdConfig) -> None:
        (self.path / "config.toml").write_text(dump_config(cfg), encoding="utf-8")

    def append_window(self, rec: WindowRecord, extra: dict[str, Any]) -> None:
        """Append one window's line to windows.jsonl (times less ``time_origin_s()``)."""
        row = {**rec.as_dict(), **extra}
        if self.time_origin_s is not None:
            origin_s = self.time_origin_s()
            row["t_start_s"] -= origin_s
            row["t_end_s"] -= origin_s
        line = (json.dumps(row, allow_nan=True) + "\n").encode("utf-8")
        # Unbuffered: a buffer would try the failed bytes again at close, after the cut.
        with self.windows_path.open("a+b", buffering=0) as f:
            _drop_cut_line(f)
            end = f.seek(0, os.SEEK_END)
            try:
                view = memoryview(line)
                while view:  # a full disk may take part of it, then refuse the rest
                    view = view[f.write(view):]
            except OSError:
                # Cut the part it took now, so the file stays whole lines even if no
                # later window is written (it ended in a cut line, which `fcpd report`
                # blamed on a kill; a review, 2026-12-21).
                with contextlib.suppress(OSError):
                    f.truncate(end)
                raise

    def write_summary(self, summary: dict[str, Any]) -> None:
        self.rewrite_summary(self.path, summary)

    @staticmethod
    def rewrite_summary(run_dir: Path, summary: dict[str, Any]) -> None:
        """Replace ``run_dir/summary.json`` atomically (e.g. to add the report's path)."""
        replace_atomically(run_dir / "summary.json",
                           (jsonsafe.dumps(summary, indent=2) + "\n").encode("utf-8"))


def _drop_cut_line(f: BinaryIO) -> None:
    """Truncate a last line written only in part (a full disk cut the previous append;
    the print goes on after one), so the next line does not run into it and the file stays
    one record per line. Only the tail is read."""
    size = f.seek(0, os.SEEK_END)
    if size == 0:
        return
    f.seek(size - 1)
    if f.read(1) == b"\n":
        return
    start = max(0, size - (1 << 20))
    f.seek(start)
    tail = f.read()
    cut = tail.rfind(b"\n")
    f.truncate(start + cut + 1 if cut >= 0 else (0 if start == 0 else size))
    f.seek(0, os.SEEK_END)
