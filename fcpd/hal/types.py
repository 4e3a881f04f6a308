"""Value types that cross the HAL boundary."""

from __future__ import annotations

import math
from dataclasses import dataclass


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
