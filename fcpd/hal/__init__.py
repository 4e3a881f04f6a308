"""Hardware abstraction layer: the interfaces the control loop talks to, their value types,
the clock, and (in :mod:`fcpd.hal.sim`) a simulated printer behind the same interfaces."""

from fcpd.hal.clock import Clock, MonotonicClock, VirtualClock
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor, SensorClosedError
from fcpd.hal.types import ForceSample, MotionState

__all__ = [
    "Clock",
    "FeedDrive",
    "ForceSample",
    "ForceSensor",
    "MonotonicClock",
    "MotionMonitor",
    "MotionState",
    "SensorClosedError",
    "VirtualClock",
]
