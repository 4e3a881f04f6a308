"""A finished run folder read back: windows, summary and traces (no plotting here)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fcpd.trace import read_window


class RunFolderError(ValueError):
    """The folder is not a readable fcpd run folder; the message says what is missing."""


@dataclass(frozen=True)
class RunData:
    """What a report needs of one run."""

    path: Path
    windows: list[dict[str, Any]]  # every line of windows.jsonl, in order
    summary: dict[str, Any]  # {} when the run has no summary.json (it was killed)
    # The line number of a last line cut short (a run killed while writing it), left out.
    incomplete_line: int | None = None

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def label(self) -> str:
        """Short legend text: the folder name and whether it used transfer."""
        n = self.summary.get("transfer_prior_trials") or 0
        return f"{self.name} ({'transfer, ' + str(n) + ' trials' if n else 'no transfer'})"

    @property
    def scored(self) -> list[dict[str, Any]]:
        """Complete PID windows with a cost, in order. A relay autotune's window is no
        controller's trial (it was drawn as the "initial controller", all gains 0)."""
        return [w for w in self.windows
                if w.get("status") == "ok" and w.get("rmse_n") is not None
                and w.get("samples_n", 0) > 0 and not w.get("relay")]

    def costs(self) -> tuple[np.ndarray, np.ndarray]:
        """(window index, RMSE in N) of the scored windows."""
        ok = self.scored
        return (np.array([w["index"] for w in ok], dtype=int),
                np.array([w["rmse_n"] for w in ok], dtype=float))

    def best_so_far(self) -> np.ndarray:
        """Lowest RMSE measured up to each scored window (the convergence curve)."""
        return np.minimum.accumulate(self.costs()[1])

    def window(self, index: int) -> dict[str, Any] | None:
        return next((w for w in self.windows if w["index"] == index), None)

    @property
    def initial_window(self) -> int | None:
        ok = self.scored
        return ok[0]["index"] if ok else None

    @property
    def best_window(self) -> int | None:
        """The model's best controller (summary), else the lowest measured RMSE."""
        best = self.summary.get("best_window")
        if isinstance(best, int):
            return best
        idx, cost = self.costs()
        return int(idx[int(np.argmin(cost))]) if len(cost) else None

    def trace(self, index: int) -> dict[str, np.ndarray] | None:
        """The recorded trace of a window, or None (runs before traces existed). A trace
        file that cannot be read raises :class:`RunFolderError`."""
        try:
            return read_window(self.path, index)
        except (OSError, ValueError, KeyError, EOFError) as exc:
            raise RunFolderError(f"{self.path}: the trace of window {index} cannot be read"
                                 f" ({exc})") from exc


def load_run(path: str | Path) -> RunData:
    """Read a run folder written by ``fcpd --simulate``. A last line of windows.jsonl cut
    short (no newline; a killed run) is left out and named in ``incomplete_line``; any
    other line that is not a window record raises :class:`RunFolderError`."""
    p = Path(path)
    windows_path = p / "windows.jsonl"
    if not p.is_dir():
        raise RunFolderError(f"{p}: no such folder (expected a run folder from fcpd --simulate)")
    if not windows_path.is_file():
        raise RunFolderError(f"{p}: not a run folder (no windows.jsonl)")
    windows: list[dict[str, Any]] = []
    try:
        text = windows_path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise RunFolderError(f"{windows_path}: not UTF-8 text (byte {exc.start})") from exc
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    incomplete: int | None = None
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            # Each line is written whole with its newline: a last line without one is a
            # write cut short (a killed run), not damage, and only that line is lost.
            if lineno == len(lines) and not text.endswith("\n"):
                incomplete = lineno
                break
            raise RunFolderError(f"{windows_path}:{lineno}: not JSON: {exc.msg}") from exc
        if not isinstance(rec, dict) or not isinstance(rec.get("index"), int):
            raise RunFolderError(f"{windows_path}:{lineno}: not a window record")
        if (problem := _record_problem(rec)) is not None:
            raise RunFolderError(f"{windows_path}:{lineno}: {problem}")
        if isinstance(rec.get("rmse_n"), float) and math.isnan(rec["rmse_n"]):
            rec["rmse_n"] = None
        windows.append(rec)
    summary: dict[str, Any] = {}
    summary_path = p / "summary.json"
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise RunFolderError(f"{summary_path}: not JSON: {exc.msg}") from exc
        except UnicodeDecodeError as exc:
            raise RunFolderError(f"{summary_path}: not UTF-8 text (byte {exc.start})") from exc
        if not isinstance(summary, dict):
            raise RunFolderError(f"{summary_path}: not a run summary (a JSON object)")
    return RunData(p, windows, summary, incomplete)


_GAINS = ("kp", "ki", "kd", "kdd")


def _record_problem(rec: dict[str, Any]) -> str | None:
    """What is wrong with a window record that would break the report, or None."""
    gains = rec.get("gains")
    if not isinstance(gains, dict) or not all(
            isinstance(gains.get(k), int | float) and not isinstance(gains.get(k), bool)
            for k in _GAINS):
        return "no gains (kp, ki, kd, kdd) in this window record"
    for key in ("rmse_n", "force_max_n", "t_start_s", "t_end_s"):
        value = rec.get(key)
        if value is not None and (isinstance(value, bool)
                                  or not isinstance(value, int | float)):
            return f"{key} is not a number (got {value!r:.40})"
    return None
