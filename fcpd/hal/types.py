"""Value types that cross the HAL boundary."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass


def with_superseded_peak(newer: ForceSample, older: ForceSample) -> ForceSample:
    """``newer``, carrying ``older``'s force (and the peak it carried) in its
    ``peak_n``: ``older`` will never be a tick of its own."""
    peak_n = max(newer.peak_n, older.peak_n, older.force_n)
    return newer if peak_n == newer.peak_n else dataclasses.replace(newer, peak_n=peak_n)


@dataclass(frozen=True, slots=True)
class ForceSample:
    """One force measurement.

    ``t_s`` is the monotonic time the sample was taken (sensor clock mapped to the daemon's
    clock); ``seq`` increases by one per sample period, so a gap means lost samples.
    ``peak_n`` is the largest force of the samples this one superseded (those that came
    with it, too late to be ticks of their own; −inf when none), so that the force limits
    still see every sample the loop skips.
    """

    t_s: float
    seq: int
    force_n: float
    peak_n: float = -math.inf


@dataclass(frozen=True, slots=True)
class MotionState:
    """What the motion system (the PLC) is doing, as far as extrusion cares."""

    t_s: float
    printing: bool
    head_speed_mm_s: float
    x_mm: float = 0.0
    y_mm: float = 0.0
    layer: int = 0
