"""The daemon: wires the control loop and the tuner over one HAL.

The same code runs in production and in simulation; only the HAL differs. Two tasks:

* ``fcpd-control`` — :class:`fcpd.loop.control.ControlLoop`, paced by the sensor;
* ``fcpd-tuner`` — takes each finished window, tells the tuner its cost, asks for the next
  gains and hands them to the loop. On real time the GP numerics run in a worker process so
  the event loop never waits on them; on virtual time they run inline, which keeps a
  simulation deterministic.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
from collections.abc import Awaitable, Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field

import structlog

from fcpd.config import FcpdConfig
from fcpd.hal.clock import Clock
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor
from fcpd.loop.control import ControlLoop, LoopStats
from fcpd.loop.gains import Gains
from fcpd.loop.window import WindowRecord
from fcpd.tuner.bo import Incumbent, Tuner

log = structlog.get_logger("fcpd.daemon")


@dataclass(frozen=True)
class Hal:
    """The hardware a daemon runs against."""

    sensor: ForceSensor
    feed: FeedDrive
    motion: MotionMonitor
    clock: Clock


@dataclass(frozen=True)
class WindowEvent:
    """Published after each finished window."""

    record: WindowRecord
    best: Incumbent | None
    next_gains: Gains | None


@dataclass
class DaemonResult:
    records: list[WindowRecord] = field(default_factory=list)
    best: Incumbent | None = None
    stats: LoopStats = field(default_factory=LoopStats)
    interrupted: bool = False


WindowHandler = Callable[[WindowEvent], Awaitable[None]]


def _warm_up() -> None:
    """Runs in the worker at start-up: import the GP stack (≈ 1-2 s) before it is needed."""
    import fcpd.tuner.bo  # noqa: F401


def _worker_pool() -> ProcessPoolExecutor:
    # forkserver: never fork a process that has threads (the sensor clock, the loop).
    pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("forkserver"))
    pool.submit(_warm_up)  # so the first proposal does not wait for the worker to start
    return pool


class Daemon:
    """One printer: its control loop, its tuner and whoever listens to finished windows."""

    def __init__(
        self,
        cfg: FcpdConfig,
        hal: Hal,
        *,
        virtual_time: bool,
        max_windows: int | None,
        seed: int,
        on_window: WindowHandler | None = None,
    ) -> None:
        self.cfg = cfg
        self.hal = hal
        self.virtual_time = virtual_time
        self.max_windows = max_windows
        self.tuner: Tuner | None = Tuner(cfg.tuner, seed) if cfg.tuner.enabled else None
        manual = Gains(**cfg.tuner.manual_gains.model_dump())
        initial = self.tuner.ask() if self.tuner else manual
        self.loop = ControlLoop(
            cfg.control, cfg.window, hal.sensor, hal.feed, hal.motion, hal.clock, initial,
            wait_for_gains=virtual_time, max_windows=max_windows,
        )
        self._on_window = on_window
        self.result = DaemonResult(stats=self.loop.stats)

    def request_stop(self) -> None:
        """Stop at the next tick; the window in progress is kept as partial."""
        self.result.interrupted = True
        self.loop.request_stop()

    async def _next_gains(self, executor: Executor | None) -> Gains:
        if self.tuner is None:
            return self.loop.gains
        if executor is None:
            return self.tuner.ask()
        return await self.tuner.ask_async(executor)

    async def _tune(self, executor: Executor | None) -> None:
        while (rec := await self.loop.windows.get()) is not None:
            self.result.records.append(rec)
            next_gains: Gains | None = None
            finished = rec.status == "ok"
            if finished and self.tuner is not None:
                self.tuner.tell(rec.gains, rec.cost)
            more = self.max_windows is None or self.loop.stats.windows_n < self.max_windows
            if finished and more and not self.result.interrupted:
                next_gains = await self._next_gains(executor)
                self.loop.propose(next_gains)
            best = self.tuner.best(refit=False) if self.tuner else None
            self.result.best = best
            if self._on_window is not None:
                await self._on_window(WindowEvent(rec, best, next_gains))

    async def run(self) -> DaemonResult:
        """Run until the window budget is spent, the sensor closes or a stop is requested."""
        executor = None if self.virtual_time or self.tuner is None else _worker_pool()
        control = asyncio.create_task(self.loop.run(), name="fcpd-control")
        tuner = asyncio.create_task(self._tune(executor), name="fcpd-tuner")
        try:
            done, _ = await asyncio.wait({control, tuner}, return_when=asyncio.FIRST_COMPLETED)
            if tuner in done:
                # The tuner never ends on its own: it crashed. Stop the extruder, then report.
                self.loop.request_stop()
                await control
                tuner.result()
            control.result()
            # The loop has emitted its last window; let the tuner record it, then end.
            self.loop.windows.put_nowait(None)
            await tuner
        finally:
            for task in (control, tuner):
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            if executor is not None:
                executor.shutdown(wait=False, cancel_futures=True)
        if self.tuner is not None and self.tuner.n_observations:
            self.result.best = self.tuner.best(refit=True)
        return self.result
