"""The benchmarks' shared score, kept free of the compiled plant so analysis tools that only
read scored runs (bench.paired) import without numba."""

from __future__ import annotations

import numpy as np


def windows_to(curve: np.ndarray, f_star: float, band: float) -> int:
    """First window (1-based) from which the curve stays within (1 + band)·f*."""
    ok = curve <= (1.0 + band) * f_star
    if not ok[-1]:
        return len(curve) + 1
    bad = np.flatnonzero(~ok)
    return int(bad[-1]) + 2 if len(bad) else 1
