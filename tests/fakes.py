"""Fake HAL parts for loop tests: scripted samples on a virtual clock."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from fcpd.hal.clock import VirtualClock
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor, SensorClosedError
from fcpd.hal.types import ForceSample, MotionState


class ScriptedSensor(ForceSensor):
    """Samples at a fixed period on a virtual clock; ``force_of(t)`` gives the value and
    ``skip(seq)`` drops sequence numbers to imitate lost samples."""

    def __init__(
        self,
        clock: VirtualClock,
        period_s: float,
        force_of: Callable[[float], float],
        n_samples: int,
        skip: Callable[[int], bool] = lambda seq: False,
    ) -> None:
        self.clock = clock
        self._period_s = period_s
        self.force_of = force_of
        self.n_samples = n_samples
        self.skip = skip
        self.seq = 0

    @property
    def period_s(self) -> float:
        return self._period_s

    async def read(self) -> ForceSample:
        while True:
            self.seq += 1
            if self.seq > self.n_samples:
                raise SensorClosedError("script finished")
            if not self.skip(self.seq):
                break
        t = self.seq * self._period_s
        self.clock.advance_to(t)
        if self.seq % 100 == 0:  # let other tasks run, as the simulated printer does
            await asyncio.sleep(0)
        return ForceSample(t_s=t, seq=self.seq, force_n=self.force_of(t))


class RecordingFeed(FeedDrive):
    def __init__(self) -> None:
        self.commands: list[tuple[float, float]] = []

    def send(self, q_mm3_s: float, t_s: float) -> None:
        self.commands.append((t_s, q_mm3_s))


class StillMotion(MotionMonitor):
    def state(self) -> MotionState:
        return MotionState(t_s=0.0, printing=True, head_speed_mm_s=100.0)


class ClockedFeed(FeedDrive):
    """Passes commands on and records the clock's time at each send."""

    def __init__(self, clock: VirtualClock, inner: FeedDrive) -> None:
        self.clock = clock
        self.inner = inner
        self.times_s: list[float] = []

    def send(self, q_mm3_s: float, t_s: float) -> None:
        self.times_s.append(self.clock.now_s())
        self.inner.send(q_mm3_s, t_s)
