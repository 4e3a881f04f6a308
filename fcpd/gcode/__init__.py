"""G-code for the simulator: parse a program, plan its head speed, generate sample parts."""

from __future__ import annotations

import math
from pathlib import Path

from fcpd.config import MotionConfig
from fcpd.gcode.parse import GcodeError, Move, load_gcode, parse_gcode
from fcpd.gcode.plan import GcodeMotion

__all__ = ["GcodeError", "GcodeMotion", "Move", "load_gcode", "parse_gcode", "plan_file"]


def plan_file(path: str | Path, motion: MotionConfig,
              max_time_s: float = math.inf) -> GcodeMotion:
    """Parse and plan a G-code file with the [sim.motion] acceleration and corner speed,
    as far as ``max_time_s`` of motion reaches (the rest would never be printed)."""
    moves = load_gcode(path, motion.accel_mm_s2, max_time_s)
    return GcodeMotion(moves, motion.corner_speed_mm_s, motion.accel_mm_s2, str(path))
