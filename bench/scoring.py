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
    """The P90 of the benchmarks' tables, by numpy's "higher" rule: an observed value,
    never one interpolated between two runs, and a conservative one: the run just above
    rank 0.9 (n - 1), so the 19th of 20 runs and the 37th of 40 (the nearest-rank P90
    would be the 18th and the 36th)."""
    return float(np.percentile(values, 90, method="higher"))


def median_windows(windows: np.ndarray | Sequence[float], horizon: int) -> float:
    """The median of windows-to-band counts, where a run that never settled counts
    ``horizon + 1``: the usual median, except that when the upper of the two middle runs
    never settled it is ``horizon + 1`` (shown ">W"), not the mean of a count and the
    stand-in, a number no run had."""
    v = np.sort(np.asarray(windows, dtype=float))
    if len(v) and v[len(v) // 2] > horizon:
        return float(horizon + 1)
    return float(np.median(v))


def windows_cell(windows: float, horizon: int) -> str:
    """A window count for a table: ">W" when it is past W windows; a median between two
    counts keeps its .5 (12.5 is not 12)."""
    if windows > horizon:
        return f">{horizon}"
    return f"{windows:.0f}" if float(windows).is_integer() else f"{windows:.1f}"


def percent_cell(fraction: float) -> str:
    """A fraction as a table's percentage, one decimal."""
    return f"{100 * fraction:.1f} %"


def median_cell(windows: np.ndarray | Sequence[float], horizon: int) -> str:
    """:func:`median_windows` as a table cell (:func:`windows_cell`)."""
    return windows_cell(median_windows(windows, horizon), horizon)


def band_cells(runs: Sequence[dict[str, Any]], horizon: int) -> list[str]:
    """The cells the peer tables share for a group of scored runs (``w10``, ``w5``,
    ``regret20``, ``regret60`` keys): windows to 10 % and 5 % (median, P90), and the
    median regret at windows 20 and 60."""
    w10 = [r["w10"] for r in runs]
    w5 = [r["w5"] for r in runs]
    return [median_cell(w10, horizon), windows_cell(p90(w10), horizon),
            median_cell(w5, horizon), windows_cell(p90(w5), horizon),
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
