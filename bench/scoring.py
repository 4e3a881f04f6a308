"""The benchmarks' shared scores and their table cells, kept free of the compiled plant so
analysis tools that only read scored runs (bench.paired) import without numba."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def windows_to(curve: np.ndarray, f_star: float, band: float) -> int:
    """First window (1-based) from which the curve stays within (1 + band)·f*."""
    ok = curve <= (1.0 + band) * f_star
    if not ok[-1]:
        return len(curve) + 1
    bad = np.flatnonzero(~ok)
    return int(bad[-1]) + 2 if len(bad) else 1


def p90(values: np.ndarray | Sequence[float]) -> float:
    """The P90 of the benchmarks' tables, by the "higher" rule: an observed value (with 20
    seeds, the 18th best run), never one interpolated between two runs."""
    return float(np.percentile(values, 90, method="higher"))


def windows_cell(windows: float, horizon: int) -> str:
    """A window count for a table: ">W" when the run never settled within W windows."""
    return f">{horizon}" if windows > horizon else f"{windows:.0f}"


def percent_cell(fraction: float) -> str:
    """A fraction as a table's percentage, one decimal."""
    return f"{100 * fraction:.1f} %"


def band_cells(runs: Sequence[dict[str, Any]], horizon: int) -> list[str]:
    """The cells the peer tables share for a group of scored runs (``w10``, ``w5``,
    ``regret20``, ``regret60`` keys): windows to 10 % and 5 % (median, P90), and the
    median regret at windows 20 and 60."""
    w10 = [r["w10"] for r in runs]
    w5 = [r["w5"] for r in runs]
    return [windows_cell(float(np.median(w10)), horizon), windows_cell(p90(w10), horizon),
            windows_cell(float(np.median(w5)), horizon), windows_cell(p90(w5), horizon),
            percent_cell(float(np.median([r["regret20"] for r in runs]))),
            percent_cell(float(np.median([r["regret60"] for r in runs])))]


def f_stars_of(scored: Path) -> dict[str, float]:
    """The f* of every case ("plant/F_r" → N) in a peer scoring file (what ``python -m
    bench.peers --report`` writes); LookupError naming the file when it is missing or not
    a scoring file."""
    if not scored.is_file():
        raise LookupError(f"{scored}: no such file (it comes from python -m bench.peers"
                          " --report, which writes peers-scored.json beside its runs file)")
    try:
        return {k: float(v["f_star"]) for k, v in
                json.loads(scored.read_text(encoding="utf-8")).items()}
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        raise LookupError(f"{scored}: not a scoring file ({{\"plant/F_r\": {{\"f_star\": N,"
                          f" ...}}, ...}} as bench.peers --report writes): {exc!r}") from None
