"""The benchmarks' shared scores and their table cells, kept free of the compiled plant so
analysis tools that only read scored runs (bench.paired) import without numba."""

from __future__ import annotations

from collections.abc import Sequence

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
