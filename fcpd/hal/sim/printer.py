"""The simulated printer behind the HAL interfaces.

Two pacing modes share one plant:

* **virtual time** (default): each :meth:`read` advances a :class:`VirtualClock` by one
  sample period and steps the plant; nothing waits on real time, so a 10-minute print takes
  seconds and the same seed gives the same trace;
* **real time**: a sample-clock thread sleeps to absolute ``perf_counter`` deadlines, steps
  the plant and hands each sample to the event loop through ``call_soon_threadsafe`` (a
  self-pipe write, so the loop wakes on I/O readiness, which epoll does not round to whole
  milliseconds the way it rounds timer timeouts). This is how a real sensor paces the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import Callable

import numpy as np
import structlog

from fcpd.config import SimConfig
from fcpd.hal.clock import Clock, MonotonicClock, VirtualClock
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor, SensorClosedError
from fcpd.hal.sim.motion import PathProfile, TowerMotion
from fcpd.hal.sim.plant import ExtruderPlant
from fcpd.hal.sim.sensor import SensorModel
from fcpd.hal.types import ForceSample, MotionState, with_superseded_peak
from fcpd.rt import TIMER_SLACK_NS, set_thread_fifo, set_thread_timer_slack

log = structlog.get_logger("fcpd.sim")

# In virtual time the loop never really waits; hand control back to the event loop this
# often so signals (Ctrl-C) and other tasks still run.
_YIELD_EVERY_N = 1000


def rounded_delays(cfg: SimConfig, period_s: float) -> list[str]:
    """The plant's delays that the simulation rounds to whole sample periods at this rate
    by more than a tenth of themselves ("actuator 5 ms -> 0 ms"): the plant and the sensor
    model delay by whole periods only, so at 100 Hz both default delays vanish. Said
    rather than interpolated: a two-sample interpolation damps what oscillates at the
    Nyquist frequency, which made 100 Hz look better controlled than at 1 kHz (measured:
    docs/plant-model.md)."""
    out = []
    for name, delay_s in (("actuator", cfg.actuator.delay_s), ("sensor", cfg.sensor.delay_s)):
        kept_s = round(delay_s / period_s) * period_s
        if abs(kept_s - delay_s) > 0.1 * delay_s:
            out.append(f"{name} {delay_s * 1e3:g} ms -> {kept_s * 1e3:g} ms")
    return out


class SimulatedPrinter:
    """Plant + tower motion + sensor model, exposed as the three HAL interfaces."""

    def __init__(
        self, cfg: SimConfig, rate_hz: float, realtime: bool = False, rt_priority: int = 0,
        motion_model: PathProfile | None = None,
    ) -> None:
        """``motion_model`` replaces the tower (e.g. a planned G-code program)."""
        self.cfg = cfg
        self.period_s = 1.0 / rate_hz
        self.realtime = realtime
        rng = np.random.default_rng(cfg.seed)
        phases = (float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(0, 2 * math.pi)))
        self.motion_model: PathProfile = motion_model or TowerMotion(cfg.motion)
        self.plant = ExtruderPlant(
            cfg.plant, cfg.actuator, self.motion_model, self.period_s, ripple_phases=phases
        )
        self.sensor_model = SensorModel(cfg.sensor, self.period_s, rng)
        self.rounded_delays = rounded_delays(cfg, self.period_s)
        for what in self.rounded_delays:
            log.warning("simulated delay rounded to whole sample periods", delay=what,
                        rate_hz=rate_hz)
        self.clock: Clock = MonotonicClock() if realtime else VirtualClock()
        self.command_mm3_s = 0.0
        self.seq = 0
        self.sensor = _SimSensor(self)
        self.feed = _SimFeed(self)
        self.motion = _SimMotion(self)
        self._t0_s = self.clock.now_s()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop
        self._fresh: asyncio.Event | None = None
        self._latest: ForceSample | None = None
        self._push: Callable[[ForceSample], None] | None = None
        # Push mode (real time): the sample thread runs the control tick itself. On by
        # default; off, samples go through the event loop (for comparison in benchmarks).
        self.push_enabled = True
        # SCHED_FIFO priority of the sample-clock thread (0: the normal scheduler).
        self.rt_priority = rt_priority
        self.rt_priority_applied = False

    @property
    def origin_s(self) -> float:
        """The clock's time of the print's start: samples carry ``origin_s`` plus the
        plant's time (on real time set when the sample clock starts, with the print)."""
        return self._t0_s

    # -- one sample period ------------------------------------------------------------
    def _tick(self) -> ForceSample:
        true_f = self.plant.step(self.command_mm3_s)
        measured = self.sensor_model.measure(true_f)
        self.seq += 1
        return ForceSample(t_s=self._t0_s + self.plant.t_s, seq=self.seq, force_n=measured)

    # -- real-time sample clock -------------------------------------------------------
    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Start the real-time sample-clock thread (real-time mode only)."""
        if not self.realtime or self._thread is not None:
            return
        self._loop = loop
        self._fresh = asyncio.Event()
        self._t0_s = time.perf_counter()
        self._thread = threading.Thread(
            target=self._run_clock, name="fcpd-sim-sample-clock", daemon=True
        )
        self._thread.start()

    def _run_clock(self) -> None:
        set_thread_timer_slack(TIMER_SLACK_NS)
        if self.rt_priority:
            self.rt_priority_applied = set_thread_fifo(self.rt_priority)
            if not self.rt_priority_applied:
                log.warning("could not set SCHED_FIFO for the control thread (needs"
                            " CAP_SYS_NICE); running on the normal scheduler",
                            priority=self.rt_priority)
        period = self.period_s
        deadline = self._t0_s
        while not self._stop.is_set():
            deadline += period
            delay = deadline - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            # Physics never skips: step the plant for every period that has passed, but
            # hand over only the newest sample (the older ones are stale for a controller).
            sample = self._tick()
            while time.perf_counter() - deadline >= period:
                deadline += period
                # Skipped, but the force limits see it (in the newer one's peak).
                sample = with_superseded_peak(self._tick(), sample)
            push = self._push
            if push is not None:
                push(sample)  # the control tick runs right here, in this thread
                continue
            with contextlib.suppress(RuntimeError):  # loop already closed at shutdown
                self._loop.call_soon_threadsafe(self._deliver, sample)

    def _deliver(self, sample: ForceSample) -> None:
        # A one-slot mailbox: a sample not yet taken is replaced by the newer one, which
        # carries its peak for the force limits.
        assert self._fresh is not None
        if self._fresh.is_set() and self._latest is not None:
            sample = with_superseded_peak(sample, self._latest)
        self._latest = sample
        self._fresh.set()

    def close(self) -> None:
        """Stop the sample clock; safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None


class _SimSensor(ForceSensor):
    def __init__(self, printer: SimulatedPrinter) -> None:
        self._p = printer
        self._closed = False

    @property
    def period_s(self) -> float:
        return self._p.period_s

    async def read(self) -> ForceSample:
        p = self._p
        if self._closed:
            raise SensorClosedError("simulated sensor closed")
        if p.realtime:
            if p._fresh is None:
                p.start(asyncio.get_running_loop())
            assert p._fresh is not None
            await p._fresh.wait()
            p._fresh.clear()
            assert p._latest is not None
            return p._latest
        sample = p._tick()
        assert isinstance(p.clock, VirtualClock)
        p.clock.advance_to(sample.t_s)
        if sample.seq % _YIELD_EVERY_N == 0:
            await asyncio.sleep(0)
        return sample

    def push(self, callback: Callable[[ForceSample], None] | None) -> bool:
        p = self._p
        if not (p.realtime and p.push_enabled):
            return False
        p._push = callback
        if callback is not None and p._fresh is None:
            p.start(asyncio.get_running_loop())
        return True

    async def close(self) -> None:
        self._closed = True
        self._p.close()


class _SimFeed(FeedDrive):
    def __init__(self, printer: SimulatedPrinter) -> None:
        self._p = printer

    def send(self, q_mm3_s: float, t_s: float) -> None:
        # A float assignment is atomic under the GIL, so the sample-clock thread sees
        # either the old or the new command, never a torn one.
        self._p.command_mm3_s = q_mm3_s


class _SimMotion(MotionMonitor):
    def __init__(self, printer: SimulatedPrinter) -> None:
        self._p = printer

    def state(self) -> MotionState:
        p = self._p
        t = p.plant.t_s
        x, y, layer = p.motion_model.position_at(t)
        return MotionState(
            t_s=p._t0_s + t,
            printing=p.motion_model.printing_at(t),
            head_speed_mm_s=p.motion_model.speed_at(t),
            x_mm=x,
            y_mm=y,
            layer=layer,
        )
