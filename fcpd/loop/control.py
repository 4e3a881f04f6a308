"""The control task: one PID step per force sample, windows cut at gain swaps.

Pacing. The force sensor's own sample clock paces the loop: every sample is one tick, and
the loop does nothing between samples. A real sensor delivers samples through I/O readiness,
which the event loop does not round to whole milliseconds the way it rounds timer timeouts
(see docs/timing.md). Sensors hand over the *latest* sample; samples the loop could not take
in time show up as gaps in the sequence numbers and are counted as missed cycles, never
replayed in a burst.

Gains. The loop is the only writer of feed commands. New gains arrive from the tuner through
:meth:`ControlLoop.propose`; they are swapped in at the next tick with no window open, and
that tick opens the next window (a window in progress is never cut short for them). Until
then the previous controller keeps running, so the loop is never without a controller.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import structlog

from fcpd.config import ControlConfig, TunerConfig, WindowConfig
from fcpd.hal.clock import Clock
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor, SensorClosedError
from fcpd.hal.types import ForceSample, MotionState
from fcpd.loop.gains import Gains
from fcpd.loop.guard import GAIN_FAULTS, AbortReason, Fault, FaultKind, Guard, GuardState
from fcpd.loop.pid import DualDerivativePid
from fcpd.loop.relay import RelayController, RelayResult
from fcpd.loop.window import WindowAccumulator, WindowRecord, WindowStatus

log = structlog.get_logger("fcpd.loop")

MOTION_EVERY_N = 10

# What a relay window's record carries as its gains: it ran no PID.
RELAY_GAINS = Gains(0.0, 0.0, 0.0, 0.0)
# An abort on one of the samples after the one that opened a window, within the loop's
# dead time ([guard] dead_time_s), judges forces measured before its gains' first command
# could act through the drive and the melt (the simulated plant's dead time alone is 7
# samples at 1 kHz): it is not charged to them (_abort_window). At least this many, so
# that a superseded sample's peak (a gap of one) counts too.
INHERITED_SAMPLES = 2


def inherited_samples(dead_time_s: float, period_s: float) -> int:
    """How many samples after a window's opening one its gains cannot yet have shaped:
    the dead time in sample periods, rounded up, and at least :data:`INHERITED_SAMPLES`.
    (Until 2026-12-21 it was 2 whatever the dead time: an abort 3-7 samples in was charged
    to gains whose commands had not reached the force yet; a review.)"""
    return max(INHERITED_SAMPLES, math.ceil(dead_time_s / period_s - 1e-9))


@dataclass(slots=True)
class LoopStats:
    """Counters the loop keeps for status and benchmarks."""

    ticks_n: int = 0
    missed_cycles_n: int = 0
    windows_n: int = 0
    aborted_windows_n: int = 0
    # Windows the guard ended on their first samples, before their gains could act: not
    # charged to the gains (nor in aborted_windows_n), which run again (_abort_window).
    retried_windows_n: int = 0
    first_t_s: float = 0.0
    last_t_s: float = 0.0
    # Tick-to-tick intervals on the loop's clock: an exponential mean, and the largest
    # deviation from the nominal period since the last status read (reset by the reader).
    period_mean_s: float = 0.0
    jitter_max_s: float = 0.0
    last_force_n: float = float("nan")
    last_feed_mm3_s: float = 0.0

    @property
    def elapsed_s(self) -> float:
        """Time covered by the samples seen so far."""
        return self.last_t_s - self.first_t_s if self.ticks_n else 0.0


# How long a re-arm waits for a control tick to let go of the tick lock.
REARM_LOCK_TIMEOUT_S = 0.05


class ControlLoop:
    """Runs the PID on every force sample and emits a :class:`WindowRecord` per window.

    ``warmup_gains`` (default: ``initial_gains``) control the print before the first
    window opens. ``wait_for_gains`` makes the loop wait, at each window end, until the tuner has
    proposed the next gains. Simulation on virtual time sets it, so the tuner's answer
    lands on the same tick whatever the machine's speed (determinism); on real time it is
    off and the previous controller keeps running while the tuner computes.

    ``relay`` (the tuner's config, for ``initial = "relay"``) makes window 1 a relay
    experiment (fcpd.loop.relay) instead of a PID window; its outcome is
    :attr:`relay_result` once that window has ended, and the PID takes over after it.
    """

    def __init__(
        self,
        control: ControlConfig,
        window: WindowConfig,
        sensor: ForceSensor,
        feed: FeedDrive,
        motion: MotionMonitor,
        clock: Clock,
        initial_gains: Gains,
        *,
        wait_for_gains: bool,
        max_windows: int | None = None,
        warmup_gains: Gains | None = None,
        guard: Guard | None = None,
        recover_s: float = 1.0,
        relay: TunerConfig | None = None,
    ) -> None:
        self.control = control
        self.window = window
        self.sensor = sensor
        self.feed = feed
        self.motion = motion
        self.clock = clock
        self.reference_n = control.reference_n
        # The warm-up (before the first window) may run its own controller; the first
        # window then takes over bumplessly, inheriting the integral the warm-up built.
        self.pid = DualDerivativePid(control, warmup_gains or initial_gains, sensor.period_s)
        self.wait_for_gains = wait_for_gains
        self.max_windows = max_windows
        # None marks the end of the stream (put by the daemon once the loop has stopped).
        self.windows: asyncio.Queue[WindowRecord | None] = asyncio.Queue()
        self.stats = LoopStats()
        # Every window gets its own index, a partial one too: a window a fault cut short is
        # retried under the next index (it used to reuse its own, and the trial store, one
        # row per print and index, refused the scored retry).
        self._next_index = 1
        self._pending: Gains | None = initial_gains
        self._gains_ready = asyncio.Event()
        self._stop = asyncio.Event()
        self._acc: WindowAccumulator | None = None
        self._task: asyncio.Task[None] | None = None
        self._in_read = False
        # Push mode (real time): ticks run in the sensor's thread under this lock.
        self._push_lock = threading.Lock()
        self._push_loop: asyncio.AbstractEventLoop | None = None
        self._halted = False
        self._push_error: BaseException | None = None
        self._motion: MotionState | None = None
        self._last_seq: int | None = None
        self._t_first_window_s = 0.0
        self._t_ramp_s = 0.0  # when the reference ramp (start, re-arm) began
        # Keep each window's series (force, feed, head speed per tick) for the tuner's
        # trace model; the daemon sets it when the tuner uses one.
        self.keep_traces = False
        self._last_now_s: float | None = None
        # Safety. The guard checks each sample; after an aborted window the last gains
        # that completed a window come back for recover_s before the next trial opens.
        self.guard = guard
        self.last_good_gains = warmup_gains or initial_gains
        self.recover_s = recover_s
        self._retry_gains: Gains | None = None
        # The gains whose window an abort on its first samples sent round again: their
        # retry's own abort is charged. Cleared when a window completes, and at a re-arm.
        self._retried_gains: Gains | None = None
        # The same for a hard-limit fault within the dead time: kept across the re-arm it
        # needs, so gains that trip it again soon after their retry opens are charged (an
        # excuse at every re-arm left them never charged; a review of the fix).
        self._fault_excused_gains: Gains | None = None
        self._open_seq = -2  # the sample that opened the window in progress
        self._inherited_n = inherited_samples(
            guard.cfg.dead_time_s if guard is not None else 0.0, sensor.period_s)
        if guard is not None:
            guard.on_fault = self._on_fault
        self._relay_cfg = relay
        self._relay: RelayController | None = None  # running now (window 1)
        self.relay_result: RelayResult | None = None
        self.fault_listeners: list[Callable[[Fault], None]] = []

    @property
    def gains(self) -> Gains:
        """The gains in force now."""
        return self.pid.gains

    @property
    def relay_running(self) -> bool:
        """True while window 1's relay experiment controls instead of the PID."""
        return self._relay is not None

    @property
    def tick_lock(self) -> threading.Lock:
        """Held while a tick runs in push mode; a watchdog takes it so it never races one."""
        return self._push_lock

    def propose(self, gains: Gains) -> None:
        """Deploy ``gains`` from the next tick with no window open, which opens a new
        window: at once between windows (where the daemon proposes), else once the window
        in progress ends. A later proposal replaces one still waiting. Raises ValueError
        for a gain that is not finite (it would poison the PID and stall the drive)."""
        if not all(math.isfinite(g) for g in gains.as_tuple()):
            raise ValueError(f"gains must be finite, got {gains.as_dict()}")
        with self._push_lock:  # a tick in the sensor's thread reads and clears it
            self._pending = gains
        self._gains_ready.set()

    def request_stop(self) -> None:
        """Stop now: the loop sends zero feed and keeps the window in progress as partial.

        Works even while the loop waits for a sample that never comes (a stalled sensor):
        the wait is cancelled.
        """
        self._stop.set()
        self._gains_ready.set()
        task = self._task
        if task is None or task.done():
            return
        if asyncio.current_task() is task:
            # Asked from inside a tick (a fault seen while the virtual clock advanced): a
            # cancel now could land after the read has returned and cancel the whole run;
            # cancel the read only if the loop is still stuck in it once the tick is over.
            asyncio.get_running_loop().call_soon(self._cancel_read)
        else:
            self._cancel_read()

    def _cancel_read(self) -> None:
        task = self._task
        if task is not None and not task.done() and self._in_read:
            task.cancel()

    async def run(self) -> None:
        """Control until stopped, the window budget is spent or the sensor closes.

        Pull mode awaits ``sensor.read()`` once per tick on the event loop. If the sensor
        offers push mode (:meth:`ForceSensor.push`, real time only), each tick instead runs
        in the thread that produced the sample, with no hand-over to the event loop, and
        this coroutine just waits for the stop. Always ends with a zero feed command.
        """
        self._task = asyncio.current_task()
        try:
            # Push mode needs the loop set before the first tick arrives from the thread.
            self._push_loop = asyncio.get_running_loop()
            if not self.wait_for_gains and self.sensor.push(self._on_pushed):
                await self._run_pushed()
            else:
                self._push_loop = None
                await self._run()
        except asyncio.CancelledError:
            if not self._stop.is_set():
                raise
            # Our own request_stop cancelled a read that would not return: not an error.
            if self._task is not None:
                self._task.uncancel()
        finally:
            self.feed.stop()
            if self.guard is not None:
                # The loop has stopped on purpose: nothing is controlled any more, so the
                # watchdog must not read the silence that follows as a dropout.
                self.guard.disarm()
            if self._acc is not None:
                if self.guard is not None and self.guard.fault is not None:
                    self._push_loop = None
                    self._close_for_fault(self.stats.last_t_s, self._last_seq)
                else:
                    rec = self._finish(self._acc, "partial", "stopped")
                    self._acc = None
                    self.windows.put_nowait(rec)

    def on_sample(self, sample: ForceSample) -> bool:
        """One control tick for ``sample``: guard, PID step, feed command, window bookkeeping.

        Synchronous and cheap, so a driver may also call it straight from the callback that
        delivered the sample. Returns True when the tick closed a window.
        """
        stats = self.stats
        t = sample.t_s
        now = self.clock.now_s()
        periods = 1
        if self._last_seq is not None:
            periods = sample.seq - self._last_seq
            if periods > 1:
                stats.missed_cycles_n += periods - 1
                if self._acc is not None:
                    self._acc.missed_cycles_n += periods - 1
        else:
            stats.first_t_s = t
            self._t_first_window_s = t + self.window.warmup_s
            self._t_ramp_s = t
        if self._last_now_s is not None:
            dt = now - self._last_now_s
            stats.period_mean_s += 0.01 * (dt - stats.period_mean_s)
            dev = abs(dt - periods * self.sensor.period_s)
            stats.jitter_max_s = max(stats.jitter_max_s, dev)
        else:
            stats.period_mean_s = self.sensor.period_s
        self._last_now_s = now
        self._last_seq = sample.seq
        stats.ticks_n += 1
        stats.last_t_s = t
        stats.last_force_n = sample.force_n

        guard = self.guard
        abort: AbortReason | None = None
        if guard is not None:
            abort = guard.check_sample(now, sample.seq, sample.force_n, sample.peak_n)
            if guard.state is not GuardState.ARMED:
                # Faulted or disarmed: explicit zeros keep the drive (and the Pi's dead-man)
                # stopped; no controller runs, no window is open.
                self.feed.send(0.0, t)
                stats.last_feed_mm3_s = 0.0
                return self._close_for_fault(t, sample.seq)

        pid = self.pid
        # Soft limits judge trial controllers only: the warm-up and the recovery after an
        # abort run the last good gains, and only the hard limit applies there.
        if abort is not None and self._acc is not None:
            return self._abort_window(abort, t, sample.force_n,
                                      max(sample.force_n, sample.peak_n), periods,
                                      sample.seq)
        # Never into an open window: one the loop opened itself (the first, the retry
        # after a re-arm) runs to its end, and a proposal made meanwhile waits for it.
        if self._pending is not None and self._acc is None and t >= self._t_first_window_s:
            gains = self._pending
            self._pending = None
            relay_cfg = self._relay_cfg
            if relay_cfg is not None and self.relay_result is None and stats.windows_n == 0:
                # Window 1 of a relay autotune: a relay around the feed level the warm-up's
                # integral found; the PID waits, and takes over after it.
                trial = RelayController(self.control, relay_cfg, self.sensor.period_s,
                                        self.reference_n, pid.integral, pid.u,
                                        sample.force_n)
                if trial.why_not() is None:
                    self._relay = trial
                    gains = RELAY_GAINS
                else:
                    # No room for a swing, or a warm-up that left the force far below F_r
                    # (warmup_s = 0 or too short): a relay would hold the feed near 0 for
                    # the whole window. Window 1 runs the PID it would fall back to instead.
                    self.relay_result = trial.result(self.last_good_gains)
                    log.warning("relay autotune skipped; window 1 runs the warm-up gains",
                                reason=self.relay_result.fallback, bias_mm3_s=trial.bias)
                    pid.set_gains(gains)
            else:
                pid.set_gains(gains)
            self._acc = WindowAccumulator(
                self._next_index, gains, self.reference_n, t,
                self.window.duration_s, self.window.settle_s, self.sensor.period_s,
                # Not the relay's, and not one opened while the reference still ramps:
                # the trace model replays against a fixed F_r.
                keep_series=(self.keep_traces and self._relay is None
                             and t - self._t_ramp_s >= self.control.start_ramp_s),
            )
            self._next_index += 1
            self._open_seq = sample.seq
            if guard is not None:
                guard.new_controller()

        ref = self.reference_n
        ramp_s = self.control.start_ramp_s
        if t - self._t_ramp_s < ramp_s:
            ref *= (t - self._t_ramp_s) / ramp_s
        relay = self._relay
        u = (relay or pid).step(ref, sample.force_n, periods)
        self.feed.send(u, t)
        stats.last_feed_mm3_s = u

        acc = self._acc
        if acc is None:
            return False
        # Motion only tags the window (mean head speed, printing share, layers): reading it
        # every MOTION_EVERY_N ticks is plenty and keeps the tick cheap.
        # (Every tick when the window keeps its series: the trace model needs the head
        # speed as the force saw it.)
        if (stats.ticks_n % MOTION_EVERY_N == 0 or self._motion is None
                or acc.keeps_series):
            self._motion = self.motion.state()
        m = self._motion
        acc.add(t, sample.force_n, u, m.head_speed_mm_s, m.printing, m.layer)
        if not acc.done(t):
            return False
        self._acc = None
        stats.windows_n += 1
        self._retried_gains = None  # a later window on these gains may be retried again
        self._fault_excused_gains = None
        if relay is None:
            self.last_good_gains = acc.gains
        self._emit(self._finish(acc, "ok"))
        return True

    def _finish(self, acc: WindowAccumulator, status: WindowStatus,
                cut_short: str | None = None) -> WindowRecord:
        """The record of a window that ends now. Ending the relay's window hands control
        to the PID (bumplessly, at the relay's bias) on the last good gains; ``cut_short``
        says why the relay ended before its time, if it did."""
        relay = self._relay
        if relay is None:
            return acc.finish(status=status)
        self._relay = None
        result = relay.result(self.last_good_gains,
                              None if status == "ok" else cut_short or status)
        self.relay_result = result
        self.pid.resume(relay.bias, relay.u)
        self.pid.set_gains(self.last_good_gains)
        if result.fallback is None:
            assert result.estimate is not None
            log.info("relay autotune done", gains=str(result.gains),
                     cycles=result.estimate.cycles_n,
                     period_s=round(result.estimate.period_s, 4),
                     amplitude_n=round(result.estimate.amplitude_n, 4),
                     ultimate_gain=round(result.estimate.ultimate_gain, 3))
        elif status == "partial":
            # A stop or a fault not of the relay's making: nothing failed to tune.
            log.info("relay autotune cut short; the warm-up gains hold until it runs again",
                     reason=result.fallback, gains=str(result.gains))
        else:
            log.warning("relay autotune gave no controller; falling back to the warm-up"
                        " gains", reason=result.fallback, gains=str(result.gains))
        rec = acc.finish(status=status)
        return dataclasses.replace(rec, relay=True,
                                   extra={**rec.extra, "relay": result.as_dict()})

    def _emit(self, rec: WindowRecord) -> None:
        if self._push_loop is not None:  # called from the sensor's thread
            self._push_loop.call_soon_threadsafe(self.windows.put_nowait, rec)
        else:
            self.windows.put_nowait(rec)

    def _abort_window(self, reason: AbortReason, t: float, force_n: float,
                      tripped_n: float, periods: int, seq: int) -> bool:
        """The guard ended the window early: record it, bring the last good gains back.
        ``force_n`` is this tick's force (the PID steps on it, over ``periods``, as
        every tick does); ``tripped_n`` the force that tripped the guard (a superseded
        sample's peak, perhaps)."""
        acc = self._acc
        assert acc is not None
        self._acc = None
        if self.guard is not None:
            counts = self.guard.aborts_n
            counts[reason] = counts.get(reason, 0) + 1
        # On the window's first samples (INHERITED_SAMPLES, counted by sequence number: a
        # timestamp's jitter moved a time test by a tick) the force was measured before
        # the new gains' first command could act: what tripped is the predecessor's doing.
        # The abort stands, but the window is partial, not charged to gains that have not
        # yet acted, and they run once more after the recovery; an abort on that retry is
        # theirs. Until 2026-12-21 it was told with the capped cost (found by review).
        # Later aborts are the gains' own (a controller that oscillates trips 0.3-0.5 s
        # in), and a second run would only repeat a bad controller.
        before_acting = seq - self._open_seq <= self._inherited_n
        inherited = (self._relay is None and before_acting and self._pending is None
                     and self._retried_gains != acc.gains)
        if inherited:
            self._retried_gains = acc.gains
            self._pending = acc.gains
            self.stats.retried_windows_n += 1
        else:
            self._retried_gains = None
            self.stats.windows_n += 1
            self.stats.aborted_windows_n += 1
        rec = self._finish(acc, "partial" if inherited else "aborted", str(reason))
        rec = dataclasses.replace(rec, extra={**rec.extra, "abort_reason": str(reason),
                                              "abort_force_n": tripped_n,
                                              **({"retried": True} if inherited else {})})
        log.warning("window aborted by the guard; last good gains restored"
                    + ("; on its first samples, so not charged to its gains, which run again"
                       if inherited else ""),
                    window=rec.index, reason=str(reason), force_n=round(tripped_n, 4),
                    gains=str(acc.gains), restored=str(self.last_good_gains))
        self.pid.set_gains(self.last_good_gains)
        self._t_first_window_s = t + self.recover_s
        u = self.pid.step(self.reference_n, force_n, periods)
        self.feed.send(u, t)
        self._emit(rec)
        return True

    def _close_for_fault(self, t: float, seq: int | None) -> bool:
        """While not armed: end the open window (once) and keep its gains for a retry.
        ``seq``: the last sample's sequence number (a hard limit tripped within the dead
        time after the window opened is its predecessor's doing, as in _abort_window)."""
        acc = self._acc
        if acc is None:
            return False
        self._acc = None
        fault = self.guard.fault if self.guard is not None else None
        by_gains = fault is not None and fault.kind in GAIN_FAULTS
        relay = self._relay is not None
        inherited = (by_gains and not relay and seq is not None
                     and seq - self._open_seq <= self._inherited_n
                     and self._fault_excused_gains != acc.gains)
        if inherited:
            # Charged to the gains until 2026-12-21 (a review): they run again once
            # re-armed, as after any fault that is not theirs, once; a second such fault
            # on their retry is theirs.
            by_gains = False
            self._fault_excused_gains = acc.gains
            self.stats.retried_windows_n += 1
        rec = self._finish(acc, "aborted" if by_gains else "partial",
                           str(fault.kind) if fault is not None else "fault")
        if fault is not None:
            rec = dataclasses.replace(rec, extra={**rec.extra, "fault": str(fault.kind),
                                                  **({"retried": True} if inherited else {})})
        if by_gains:
            self.stats.windows_n += 1
            self.stats.aborted_windows_n += 1
        elif not relay:
            # Not the controller's fault: try the same gains again once re-armed. (A relay
            # cut short is not retried: the manual gains come back, see rearm.)
            self._retry_gains = acc.gains
        self._emit(rec)
        return by_gains

    def _on_fault(self, fault: Fault) -> None:
        # Runs in whichever thread tripped the guard (a tick, the watchdog): the feed
        # stops here and now; the listeners (the daemon) hand the rest to the event loop.
        # The window is named now: by the time the event loop logs the fault, a tick in the
        # sensor's thread has closed it and the next index is current.
        fault.details.setdefault("window", self.window_index)
        self.feed.stop()
        self.stats.last_feed_mm3_s = 0.0
        for listener in self.fault_listeners:
            listener(fault)

    @property
    def window_index(self) -> int:
        """The index of the window open now, or of the next one to open."""
        acc = self._acc
        return acc.index if acc is not None else self._next_index

    @property
    def window_open(self) -> bool:
        """Whether a window is open now (not during the warm-up, nor while faulted)."""
        return self._acc is not None

    def rearm(self) -> str | None:
        """Resume control after a fault: None on success, else why it was refused.

        The controller restarts from rest on the last good gains and a fresh warm-up; the
        window the fault interrupted (if not the gains' fault) is tried again.
        """
        if self.guard is None:
            return None
        down = self.links_down(for_arming=True)
        if down:
            return f"link down: {', '.join(down)}"
        # A tick holds the lock for well under a period; one that does not let go is hung,
        # and waiting for it would stall the event loop this runs on.
        if not self._push_lock.acquire(timeout=REARM_LOCK_TIMEOUT_S):
            return "a control tick is still running (hung?): not re-armed"
        try:
            why = self._rearm_locked(self.guard)
        finally:
            self._push_lock.release()
        if why is not None:
            return why
        self._gains_ready.set()
        log.info("re-armed", gains=str(self.last_good_gains))
        return None

    def _rearm_locked(self, guard: Guard) -> str | None:
        why = guard.rearm(self.clock.now_s(), motion_t_s=self.motion.state().t_s,
                          bad_frames_in_row=self.sensor.bad_frames_in_row)
        if why is not None:
            return why
        try:
            # Under the lock the watchdog takes: it never sees an armed guard over a drive
            # not armed yet (a self-disarmed stepper's link_up is False until its arm),
            # which latched link_lost just after a re-arm that reported success.
            self.feed.arm()
        except Exception as exc:  # the drive refuses (its link dropped just now)
            why = f"the feed drive could not be armed: {exc}"
            guard.trip(FaultKind.LINK_LOST, self.clock.now_s(), why)
            return why
        self.pid.reset(0.0)
        self.pid.set_gains(self.last_good_gains)
        self._retried_gains = None  # the window after a re-arm starts from rest
        self._t_first_window_s = self.stats.last_t_s + self.window.warmup_s
        self._t_ramp_s = self.stats.last_t_s
        if self._pending is None:
            self._pending = self._retry_gains or self.last_good_gains
        self._retry_gains = None
        return None

    def watch(self, now_s: float, slow: bool = True) -> None:
        """The guard's checks for what does not happen (called by a watchdog). ``slow``
        adds the checks that read the motion state, the links and the frame counters."""
        guard = self.guard
        if guard is None or guard.state is not GuardState.ARMED:
            return
        if not slow:
            # The sensor's link state is one attribute read: enough to name an unplugged
            # sensor as such in the fast check too.
            guard.poll(now_s, links_down=() if self.sensor.link_up else ("sensor",),
                       frozen_in_row=self.sensor.frozen_in_row)
            return
        guard.poll(now_s, motion_t_s=self.motion.state().t_s,
                   bad_frames_in_row=self.sensor.bad_frames_in_row,
                   links_down=self.links_down(), frozen_in_row=self.sensor.frozen_in_row)

    def links_down(self, for_arming: bool = False) -> tuple[str, ...]:
        """Names of the HAL links that report themselves down; ``for_arming``: judge the
        feed drive by whether an arm would find it ready (:attr:`FeedDrive.can_arm`)."""
        feed_up = self.feed.can_arm if for_arming else self.feed.link_up
        parts = (("sensor", self.sensor.link_up), ("feed", feed_up),
                 ("motion", self.motion.link_up))
        return tuple(name for name, up in parts if not up)

    # -- push mode: the sensor calls us from its own thread --------------------------------
    def _on_pushed(self, sample: ForceSample) -> None:
        with self._push_lock:
            if self._halted:
                return
            try:
                closed = self.on_sample(sample)
            except BaseException as exc:
                # A tick that fails must not leave the last command in force: stop the
                # feed here, in this thread, and hand the error to the event loop.
                self._halt_in_thread(exc)
                return
            if closed and self.max_windows is not None and (
                self.stats.windows_n >= self.max_windows
            ):
                self._halt_in_thread(None)

    def _halt_in_thread(self, error: BaseException | None) -> None:
        """Under the push lock: no more ticks, zero feed now, wake the event loop."""
        self._halted = True
        self._push_error = error
        self.feed.stop()
        if self.guard is not None:
            # The ticks end here, not when the event loop gets to it (busy with the tuner's
            # last refit, 100+ ms), so the watchdog must not read the silence until then as
            # a dropout: every bounded run on the links used to end on a false
            # sensor_dropout fault. run()'s finally would disarm it just the same.
            self.guard.disarm()
        assert self._push_loop is not None
        self._push_loop.call_soon_threadsafe(self._stop.set)

    async def _run_pushed(self) -> None:
        """Wait while the sensor's thread runs the ticks, until stopped."""
        try:
            await self._stop.wait()
        finally:
            # No tick runs past this point, and one under way (perhaps past its guard check
            # when a fault latched from outside it, the supervisor's task_crashed) ends
            # first, so run()'s last stop comes after its command. Unbounded on purpose: a
            # bound would let a hung tick's late command land after that stop and stay;
            # while it hangs the watchdog's dropout check has stopped the feed
            # (tests/test_guard.py, the racing tick).
            with self._push_lock:
                self._halted = True
            self.sensor.push(None)
            self._push_loop = None
        if self._push_error is not None:
            raise RuntimeError("control tick failed in the sensor thread") from self._push_error

    async def _run(self) -> None:
        read = self.sensor.read
        on_sample = self.on_sample
        stop = self._stop
        while not stop.is_set():
            self._in_read = True
            try:
                sample = await read()
            except SensorClosedError:
                log.info("sensor closed, stopping loop")
                return
            finally:
                self._in_read = False
            if stop.is_set():
                return
            if not on_sample(sample):
                continue
            if stop.is_set():  # a fault's stop request, made during the tick
                return
            if self.max_windows is not None and self.stats.windows_n >= self.max_windows:
                return
            if self.wait_for_gains:
                self._gains_ready.clear()
                if self._pending is None:
                    await self._gains_ready.wait()
