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
import collections
import contextlib
import dataclasses
import math
import multiprocessing
import os
import select
import signal
import threading
import time
from collections.abc import Awaitable, Callable, Coroutine, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import structlog

from fcpd.config import FcpdConfig
from fcpd.hal.clock import Clock
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor
from fcpd.loop.control import ControlLoop, LoopStats
from fcpd.loop.gains import Gains
from fcpd.loop.guard import Fault, FaultKind, Guard, GuardState
from fcpd.loop.relay import RelayResult
from fcpd.loop.watchdog import Watchdog
from fcpd.loop.window import WindowRecord, WindowSeries
from fcpd.rt import tune_for_realtime
from fcpd.sdnotify import Notifier
from fcpd.tuner.bo import Incumbent, PriorTrial, Tuner
from fcpd.tuner.tracemodel import WindowTrace

log = structlog.get_logger("fcpd.daemon")


@dataclass(frozen=True)
class Hal:
    """The hardware a daemon runs against.

    ``links_status`` (optional) describes the links for the status API: per link its
    state and counters (reconnects, bad frames, ...), as plain data.
    """

    sensor: ForceSensor
    feed: FeedDrive
    motion: MotionMonitor
    clock: Clock
    links_status: Callable[[], dict[str, dict[str, Any]]] | None = None


@dataclass(frozen=True)
class WindowEvent:
    """Published after each finished window."""

    record: WindowRecord
    best: Incumbent | None
    next_gains: Gains | None
    best_window: int | None = None  # the window number the incumbent was deployed in


@dataclass
class DaemonResult:
    records: list[WindowRecord] = field(default_factory=list)
    # The windows the tuner was told, in order: the tuner's observation indices (an
    # Incumbent's index) count these. A window the tuner refused is in records only.
    told: list[WindowRecord] = field(default_factory=list)
    best: Incumbent | None = None
    # What the relay autotune measured or why it gave nothing (initial = "relay").
    relay: RelayResult | None = None

    def record_of(self, incumbent: Incumbent | None) -> WindowRecord | None:
        """The window an incumbent was deployed in (its index counts the windows told)."""
        if incumbent is None or not 0 <= incumbent.index < len(self.told):
            return None
        return self.told[incumbent.index]
    stats: LoopStats = field(default_factory=LoopStats)
    interrupted: bool = False
    faults: list[Fault] = field(default_factory=list)


class TaskCrashError(Exception):
    """A supervised task died. The extruder was stopped before this was raised, and every
    window that had ended was still handed to the record and window handlers; ``result``
    holds what the daemon did up to the crash."""

    def __init__(self, task: str, error: BaseException,
                 result: DaemonResult | None = None) -> None:
        super().__init__(f"task {task} crashed: {error!r}; the extruder was stopped")
        self.task = task
        self.error = error
        self.result = result


WindowHandler = Callable[[WindowEvent], Awaitable[None]]
# Called on the event loop as soon as a window ends, before the tuner fits: it returns at
# once, with the task that keeps the window (or None when nothing is kept).
RecordHandler = Callable[[WindowRecord], "asyncio.Task[None] | None"]


# After this many tuner failures in a row the print goes on with the best controller so
# far, untuned, rather than asking a broken tuner again every window.
MAX_TUNER_FAILURES = 3
# The snapshot's jitter peak is the largest of this long: longer than a Prometheus scrape
# interval, so a scrape sees every peak whoever else reads the status.
JITTER_HOLD_S = 60.0


# The worker's scheduling priority relative to the daemon (higher = yields more readily).
WORKER_NICE = 10
# How long the daemon waits at start-up for the tuner's worker to import the GP stack
# before it starts controlling anyway (the tuner's fallback then handles a dead worker).
WORKER_START_TIMEOUT_S = 30.0
# How long a proposal from the worker may take before it counts as a tuner failure and
# the worker is replaced. A GP step takes 0.1-0.3 s, a trace-model step 0.05-0.15 s
# (docs/tuner.md); a worker that hangs (stopped, swapping) held the next window back for
# ever, and a stop with it (review).
ASK_TIMEOUT_S = 30.0
# After a crash, how long the window handler under way may take to finish (a slow disk).
WRITE_AFTER_CRASH_TIMEOUT_S = 10.0


def _gone(pid: int) -> bool:
    """Whether process ``pid`` has ended (a zombie has; a pid taken by another user's
    process is taken as ended)."""
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[-1].split()[:1] == ["Z"]


def _exit_with(daemon_pid: int) -> None:
    """Block until the daemon's process has ended, then end this one."""
    try:
        fd = os.pidfd_open(daemon_pid)
    except (AttributeError, OSError):  # no pidfd (Linux < 5.3): ask once a second
        while not _gone(daemon_pid):
            time.sleep(1.0)
        os._exit(0)
    select.select([fd], [], [])  # a pidfd turns readable when its process exits
    os._exit(0)


def _worker_init(daemon_pid: int) -> None:
    """In the tuner's worker: leave Ctrl-C and SIGTERM to the daemon, which stops cleanly
    and then shuts the worker down (a terminal's Ctrl-C reaches the whole process group).
    Run at a lower priority with a single BLAS thread, so that on a small machine the GP
    fit never takes the core the control loop needs. End when the daemon ends: one killed
    with SIGKILL cannot shut the worker down, and the worker, which holds both ends of
    its own call queue, would wait for work for ever (outside systemd's cgroup, which
    kills it, every `kill -9` left one behind, with the forkserver)."""
    threading.Thread(target=_exit_with, args=(daemon_pid,), name="fcpd-worker-parent",
                     daemon=True).start()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # A SIGHUP is the daemon's too (a reload, or a terminal's hangup, which reaches the
    # whole process group): by default it killed the worker, and the tuner fell back.
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICE)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    import fcpd.tuner.bo  # noqa: F401 - import the GP stack (1-2 s) before it is needed


def worker_pool() -> ProcessPoolExecutor:
    """The tuner's worker process, as the daemon runs it on real time."""
    # forkserver: never fork a process that has threads (the sensor clock, the loop).
    pool = ProcessPoolExecutor(
        max_workers=1, mp_context=multiprocessing.get_context("forkserver"),
        initializer=_worker_init, initargs=(os.getpid(),),
    )
    pool.submit(int)  # start the worker now, not on the first proposal
    return pool


def _end_worker(pool: Executor) -> None:
    """Shut ``pool`` down and end its process, which may be running a call nobody will
    take (hung, or abandoned by a stop) or still starting; an idle one loses nothing.
    Python joins a pool's manager thread at exit, and that waits for the call: until
    2026-12-21 a hung worker kept the daemon from exiting. SIGKILL, since the worker
    ignores SIGTERM (_worker_init) and a stopped process takes no other;
    ProcessPoolExecutor has no public way to before Python 3.14."""
    # (Read before shutdown, which forgets them.)
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        with contextlib.suppress(Exception):  # already gone
            proc.kill()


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
        on_record: RecordHandler | None = None,
        prior: Sequence[PriorTrial] = (),
        stop_on_fault: bool | None = None,
        latched: Fault | None = None,
        on_latch: Callable[[Fault | None], None] | None = None,
    ) -> None:
        """``latched``: start with this fault latched (the restart interlock), whatever
        ``arm_on_start`` says. ``on_latch`` hears every fault latched and every re-arm
        (None), on the event loop, to keep them across a restart. ``[tuner] initial =
        "auto"`` is resolved here (``FcpdConfig.first_controller``)."""
        if cfg.tuner.initial == "auto":
            first = cfg.first_controller
            why = ("[tuner.manual_gains] is given" if cfg.tuner.manual_gains is not None
                   else "no [tuner.manual_gains] given" if first == "relay"
                   else "the window is too short for a relay to measure")
            log.info("first controller", initial=first, because=why)
        for advice in cfg.advisories():
            log.warning("config", advice=advice)
        cfg = cfg.resolved()
        self.cfg = cfg
        self.hal = hal
        self.virtual_time = virtual_time
        self.max_windows = max_windows
        self.tuner: Tuner | None = (
            Tuner(cfg.tuner, seed, reference_n=cfg.control.reference_n, prior=prior)
            if cfg.tuner.enabled else None
        )
        manual = Gains(**cfg.tuner.first_gains().model_dump())
        # With earlier prints the first proposal is a GP fit (the zero-shot pick): on the
        # real clock it runs in the worker before the loop starts (_run), never here, on
        # the event loop with the links open. A cold start's first controller is a design
        # point, and virtual time fits inline anyway.
        self._initial_deferred = (self.tuner is not None and self.tuner.transfer
                                  and not virtual_time)
        initial = (self.tuner.ask() if self.tuner is not None and not self._initial_deferred
                   else manual)
        # The warm-up always runs the first controller (manual_gains, or the relay's gentle
        # warm-up gains): it builds the integral term from a cold start, which a first
        # controller with Ki ≈ 0 (a transfer zero-shot pick, or a random one) could not do.
        self.guard = Guard(cfg.guard, cfg.control.reference_n, hal.sensor.period_s)
        if latched is not None:
            latched = dataclasses.replace(latched, t_s=hal.clock.now_s())  # on this clock
            self.guard.restore(latched)
        self._restored = latched
        self._on_latch = on_latch
        # A relay autotune seeds a cold start only: with earlier prints to learn from, the
        # tuner's zero-shot pick is the better first controller.
        relay = cfg.tuner.initial == "relay" and not (self.tuner and self.tuner.transfer)
        if cfg.tuner.initial == "relay" and not relay:
            log.info("initial = relay: earlier prints' trials are given, so the transfer"
                     " prior picks the first controller instead of a relay autotune")
        self.loop = ControlLoop(
            cfg.control, cfg.window, hal.sensor, hal.feed, hal.motion, hal.clock, initial,
            wait_for_gains=virtual_time, max_windows=max_windows, warmup_gains=manual,
            guard=self.guard, relay=cfg.tuner if relay else None,
        )
        self.loop.fault_listeners.append(self._fault_from_any_thread)
        # The tuner's trace model learns from every window's series (a cold start only).
        self.loop.keep_traces = (self.tuner is not None and cfg.tuner.trace_model
                                 and not self.tuner.transfer)
        self.watchdog = Watchdog(self.loop, hal.clock)
        # A bounded run (a simulation, a test) or one on virtual time has nobody to re-arm
        # it, so a fault ends it; a service (no window budget) stays up, extruder
        # stopped, until someone re-arms it.
        if stop_on_fault is None:
            stop_on_fault = virtual_time or max_windows is not None
        self.stop_on_fault = stop_on_fault
        self._aio_loop: asyncio.AbstractEventLoop | None = None
        self._aio_thread: int | None = None
        self._extra_tasks: list[tuple[str, Coroutine[Any, Any, None]]] = []
        self._on_window = on_window
        self._on_record = on_record
        self._executor: Executor | None = None
        self.notifier = Notifier()
        # (time, peak) of each snapshot's jitter, decreasing: the peak of the last
        # JITTER_HOLD_S is at the front.
        self._jitter_peaks: collections.deque[tuple[float, float]] = collections.deque()
        self.tuner_failures = 0
        self._refused = False  # the last window told was refused by the tuner
        # The window the tuner task has handed to the record handler but not yet to the
        # window handler: after a crash, _keep_unhandled hands it on.
        self._unwritten: WindowRecord | None = None
        self._writing: asyncio.Future[None] | None = None  # the window handler under way
        self.result = DaemonResult(stats=self.loop.stats)
        self._stopping = asyncio.Event()

    def request_stop(self) -> None:
        """Stop at the next tick; the window in progress is kept as partial. Before the
        loop runs: it does not start (no worker, no arming of the feed drive)."""
        self.result.interrupted = True
        self._stopping.set()
        self.loop.request_stop()

    # -- faults --------------------------------------------------------------------------
    def _fault_from_any_thread(self, fault: Fault) -> None:
        # The feed is already stopped (the loop did it in the tripping thread); the rest
        # is event-loop work.
        loop = self._aio_loop
        if loop is None or threading.get_ident() == self._aio_thread:
            self._on_fault(fault)
        else:
            with contextlib.suppress(RuntimeError):  # the loop has closed: nothing to tell
                loop.call_soon_threadsafe(self._on_fault, fault)

    def _on_fault(self, fault: Fault) -> None:
        """One explanatory error per fault, then status; a simulation ends here."""
        self.result.faults.append(fault)
        log.error(f"FAULT {fault.kind}: {fault.message}", fault=str(fault.kind),
                  gains=str(self.loop.gains), t_s=round(fault.t_s, 4),
                  **{"window": self.loop.window_index,  # set by the loop's handler
                     **{k: v for k, v in fault.details.items() if k != "gains"}},
                  extruder="stopped", rearm="fcpd rearm" if not self.stop_on_fault else None)
        self.notifier.status(f"FAULT {fault.kind}: {fault.message} (extruder stopped)")
        if self.guard.fault is fault:
            # Not if a re-arm came between the trip (in another thread) and this handler:
            # it cleared the PLC's flag, and setting it now would pause an armed print
            # (and the interlock would keep a fault that was re-armed).
            self.hal.motion.signal_fault(True)
            if self._on_latch is not None:
                self._on_latch(fault)
        if self.stop_on_fault:
            self.loop.request_stop()

    def snapshot(self) -> dict[str, Any]:
        """The daemon's state as plain data: what ``fcpd status`` shows and the metrics
        endpoint exports. Cheap, and safe to call from the event loop at any time."""
        st = self.loop.stats
        g = self.guard
        best = self.result.best
        best_rec = self.result.record_of(best)
        last = self.result.records[-1] if self.result.records else None
        links: dict[str, dict[str, Any]] = {
            name: {"up": part.link_up}
            for name, part in (("sensor", self.hal.sensor), ("feed", self.hal.feed),
                               ("motion", self.hal.motion))
        }
        links["sensor"]["bad_frames_in_row"] = self.hal.sensor.bad_frames_in_row
        if self.hal.links_status is not None:
            for name, info in self.hal.links_status().items():
                links.setdefault(name, {}).update(info)
        jitter_s = self._jitter_held(st)
        scored = next((r for r in reversed(self.result.records) if r.scored), None)
        return {
            "state": str(g.state),
            "fault": g.fault.as_dict() if g.fault is not None else None,
            "faults_total": {str(k): v for k, v in g.faults_n.items()},
            "aborts_total": {str(k): v for k, v in g.aborts_n.items()},
            "links": links,
            "reference_n": self.cfg.control.reference_n,
            "gains": self.loop.gains.as_dict(),
            "best": None if best is None else {
                "gains": best.gains.as_dict(), "rmse_n": best.observed_cost,
                "predicted_rmse_n": best.predicted_cost,
                "window": best_rec.index if best_rec is not None else None,
            },
            "window": {"current": self.loop.window_index, "open": self.loop.window_open,
                       "completed": st.windows_n,
                       "relay_running": self.loop.relay_running,
                       # Window 1 was a relay autotune that ended (measured or not).
                       "relay_done": self.loop.relay_result is not None,
                       "aborted": st.aborted_windows_n,
                       "retried": st.retried_windows_n,
                       "last": None if last is None else {
                           "index": last.index, "status": last.status,
                           "relay": last.relay,
                           "rmse_n": None if math.isnan(last.rmse_n) else last.rmse_n,
                           "force_max_n": (None if math.isnan(last.force_max_n)
                                           else last.force_max_n)},
                       # The last cost: an aborted window's RMSE covers only its start.
                       "last_scored": None if scored is None else {
                           "index": scored.index, "rmse_n": scored.rmse_n}},
            "force": {"last_n": None if math.isnan(st.last_force_n) else st.last_force_n,
                      "feed_mm3_s": st.last_feed_mm3_s,
                      "oscillation_rms_n": g.oscillation_rms_n},
            "loop": {"rate_hz": 1.0 / self.hal.sensor.period_s, "ticks": st.ticks_n,
                     "missed_cycles": st.missed_cycles_n, "period_mean_s": st.period_mean_s,
                     "jitter_max_s": jitter_s, "elapsed_s": st.elapsed_s},
            "tuner": {"enabled": self.tuner is not None, "failures": self.tuner_failures,
                      "observations": self.tuner.n_observations if self.tuner else 0},
        }

    def _jitter_held(self, st: LoopStats) -> float:
        """The largest period jitter of the last JITTER_HOLD_S. Every reader sees the same
        peak: when each snapshot took and reset it, a /healthz probe or a status read
        erased the peak the next Prometheus scrape should have exported."""
        now_s = self.hal.clock.now_s()
        taken_s, st.jitter_max_s = st.jitter_max_s, 0.0
        peaks = self._jitter_peaks
        while peaks and peaks[-1][1] <= taken_s:
            peaks.pop()
        peaks.append((now_s, taken_s))
        while peaks[0][0] < now_s - JITTER_HOLD_S:
            peaks.popleft()
        return peaks[0][1]

    def rearm(self) -> str | None:
        """Re-arm after a fault: None when armed, else why not (the fault persists)."""
        why = self.loop.rearm()  # arms the feed drive too, under the tick lock
        if why is None:
            self.hal.motion.signal_fault(False)
            if self._on_latch is not None:
                self._on_latch(None)
            self.notifier.status("re-armed, controlling")
        else:
            log.warning("re-arm refused", reason=why)
        return why

    def _best(self, refit: bool) -> Incumbent | None:
        if self.tuner is not None:
            return self.tuner.best(refit=refit)
        # Not tuning: the best is simply the window with the lowest RMSE (its index counts
        # the same windows as a tuner's would).
        told = self.result.told
        if not any(r.scored for r in told):
            return None
        i, rec = min(((i, r) for i, r in enumerate(told) if r.scored),
                     key=lambda ir: ir[1].rmse_n)
        return Incumbent(rec.gains, i, rec.rmse_n, rec.rmse_n)

    def _fallback_gains(self) -> Gains:
        """The incumbent, or before there is one the last controller that completed a
        window (the warm-up's at first). Not the loop's current gains: after a fault they
        are the faulting window's, which a re-arm would then have deployed again as "the
        best controller so far" (until 2026-12-21)."""
        best = self._best(refit=False)
        return best.gains if best is not None else self.loop.last_good_gains

    async def _ask_worker(self, tuner: Tuner, executor: Executor) -> Gains | None:
        """The worker's proposal, or None when a stop is requested first; TimeoutError
        after ``ASK_TIMEOUT_S`` (the tuner is left as it was: it takes a proposal only
        when one arrives)."""
        ask = asyncio.ensure_future(tuner.ask_async(executor))
        stopping = asyncio.ensure_future(self._stopping.wait())
        try:
            done, _ = await asyncio.wait({ask, stopping}, timeout=ASK_TIMEOUT_S,
                                         return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopping.cancel()
            if not ask.done():
                # Also when this task is cancelled: a proposal landing later must not
                # change the Tuner behind its caller's back (found by review).
                ask.cancel()
        if ask in done:
            return ask.result()
        if stopping in done:
            return None
        raise TimeoutError(f"the tuner's worker gave no proposal in {ASK_TIMEOUT_S:g} s")

    def _replace_worker(self, old: Executor) -> None:
        """A new worker for one that died or hung."""
        _end_worker(old)
        self._executor = worker_pool()

    async def _next_gains(self) -> Gains:
        """The tuner's next proposal; on any tuner error, the best controller so far."""
        tuner = self.tuner
        if tuner is None or self.tuner_failures >= MAX_TUNER_FAILURES:
            return self._fallback_gains()
        try:
            if self._executor is None:
                gains = tuner.ask()
            else:
                asked = await self._ask_worker(tuner, self._executor)
                if asked is None:  # a stop came first: no proposal, and no failure
                    return self._fallback_gains()
                gains = asked
            # Not finite, or off the box: a tuner failure like any other (the loop refuses
            # non-finite gains itself, but that ended the daemon as a crashed task, and
            # nothing stopped a gain below the box: a negative Kp feeds the force back).
            outside = tuner.space.outside(gains)
            if outside:
                raise ValueError(f"the tuner proposed gains outside [tuner.bounds]:"
                                 f" {'; '.join(outside)}")
        except Exception as exc:
            self.tuner_failures += 1
            fallback = self._fallback_gains()
            log.error("tuner failed; deploying the best controller so far",
                      error=repr(exc), failures=self.tuner_failures,
                      gains=str(fallback), giving_up=self.tuner_failures >= MAX_TUNER_FAILURES)
            if isinstance(exc, BrokenProcessPool | TimeoutError) and self._executor is not None:
                self._replace_worker(self._executor)
            return fallback
        if not self._refused:
            self.tuner_failures = 0
        return gains

    def _window_trace(self, rec: WindowRecord,
                      series: WindowSeries | None) -> WindowTrace | None:
        """The window's series as the trace model takes it, or None: not kept (a missed
        sample, the ramp, the model off), or too short to replay (a settle time of a few
        ticks)."""
        if series is None:
            return None
        try:
            return WindowTrace.of(series.force_n, series.feed_mm3_s, series.head_speed_mm_s,
                                  series.score_from, rec.reference_n, self.cfg.control)
        except ValueError as exc:
            log.debug("window trace not used", window=rec.index, reason=str(exc))
            return None

    def _tell(self, rec: WindowRecord, relay: RelayResult | None,
              series: WindowSeries | None = None) -> None:
        """Tell the tuner a finished window. A tuner that refuses it (or fails) counts as
        a tuner failure, as a failed proposal does: the print goes on, and after
        MAX_TUNER_FAILURES in a row on the best controller so far."""
        tuner = self.tuner
        if tuner is None:
            if rec.told_to_tuner:
                self.result.told.append(rec)
            return
        try:
            if relay is not None:
                if relay.fallback is None:
                    tuner.seed_first(relay.gains)
            elif rec.scored:
                tuner.tell(rec.gains, rec.cost, self._window_trace(rec, series))
            elif rec.status == "aborted":
                # NaN: aborted before its settle time ended, nothing scored (None to the
                # tuner, which refuses a NaN RMSE since 2026-12-21).
                tuner.tell_aborted(rec.gains,
                                   rec.rmse_n if math.isfinite(rec.rmse_n) else None)
        except Exception as exc:
            # Counted until a window is told again: a proposal that succeeds in between
            # does not reset it (_next_gains), so refusals alone reach the limit.
            self.tuner_failures += 1
            self._refused = True
            log.error("tuner refused a window; printing on", error=repr(exc),
                      window=rec.index, gains=str(rec.gains), failures=self.tuner_failures)
            return
        self._refused = False
        if rec.told_to_tuner:
            self.result.told.append(rec)

    async def _tune(self) -> None:
        while (rec := await self.loop.windows.get()) is not None:
            # The series goes to the tuner alone: records are kept for the whole run, and
            # a service's run is endless (240 kB a window kept on them grew without bound:
            # a review, 2026-12-21).
            series, rec = rec.trace, dataclasses.replace(rec, trace=None)
            self.result.records.append(rec)
            self._unwritten = rec
            if self._on_record is not None:
                # Before the fit, so a crash during it loses no finished window: a fit in
                # the worker runs beside the commit; one inline (virtual time) waits for it.
                keeping = self._on_record(rec)
                if keeping is not None and self._executor is None:
                    # Shielded: if this task is cancelled, the commit still finishes (and
                    # the recorder's close waits for it).
                    await asyncio.shield(keeping)
            next_gains: Gains | None = None
            finished = rec.told_to_tuner
            relay = self.loop.relay_result if rec.relay else None
            if relay is not None:
                # The relay window is no PID trial: never told. Its gains (or the manual
                # fallback) become the first PID controller.
                finished = rec.status != "partial"
            self._tell(rec, relay, series)
            more = self.max_windows is None or self.loop.stats.windows_n < self.max_windows
            if finished and more and not self.result.interrupted:
                if relay is not None and self.tuner is None:
                    next_gains = relay.gains
                else:
                    next_gains = await self._next_gains()
                self.loop.propose(next_gains)
            # After the last window the loop has stopped, so a refit on the event loop costs
            # control nothing, and the last line agrees with the summary.
            best = self.result.best = self._best(refit=not more)
            if best is not None:
                self.notifier.status(f"window {rec.index} RMSE {rec.rmse_n:.4f} N,"
                                     f" best {best.observed_cost:.4f} N")
            self._unwritten = None
            if self._on_window is not None:
                # Shielded: a crash elsewhere cancels this task, and a handler cut short
                # (between the commit and the run folder's line) lost its window;
                # _keep_unhandled lets it finish instead.
                self._writing = asyncio.ensure_future(
                    self._on_window(self._event(rec, next_gains)))
                await asyncio.shield(self._writing)
                self._writing = None

    def _event(self, rec: WindowRecord, next_gains: Gains | None) -> WindowEvent:
        best = self.result.best
        best_rec = self.result.record_of(best)
        return WindowEvent(rec, best, next_gains, best_rec.index if best_rec else None)

    async def run(self) -> DaemonResult:
        """Run until the window budget is spent, the sensor closes or a stop is requested."""
        if self.virtual_time:
            # The GP's matrices are small; on virtual time the fits run inline, and one
            # BLAS thread beats two there (measured: 60 windows in 12.2 s instead of 15.0 s).
            from threadpoolctl import threadpool_limits

            with threadpool_limits(1):
                return await self._run()
        return await self._run()

    async def _supervise_notify(self) -> None:
        """Tell systemd we are ready once the loop ticks, and ping its watchdog while the
        loop keeps ticking or the guard is faulted or disarmed (idle on purpose): a stalled
        loop stops the pings and systemd steps in; a faulted daemon waits for a re-arm."""
        stats = self.loop.stats
        while stats.ticks_n == 0:  # noqa: ASYNC110 - the counter is the sensor thread's
            await asyncio.sleep(0.01)
        self.notifier.ready("controlling, window 1")
        interval_s = (self.notifier.watchdog_s or 2.0) / 2
        seen = stats.ticks_n
        while True:
            await asyncio.sleep(interval_s)
            # Faulted or disarmed, no ticks are due (a lost sensor sends none): the daemon
            # is idle on purpose, not hung, and this coroutine running shows the event loop
            # alive. Pinging only on ticks let systemd restart a faulted daemon, and the new
            # process came up armed, extruding without anyone's re-arm.
            if stats.ticks_n > seen or self.guard.state is not GuardState.ARMED:
                self.notifier.watchdog()
            seen = stats.ticks_n

    async def _worker_ready(self, pool: ProcessPoolExecutor) -> None:
        """Wait, without blocking the event loop, until the tuner's worker has started and
        imported the GP stack, so that its 1-2 s of start-up CPU is spent before the loop
        controls. On a 2-core machine, 2 of 18 solo runs of tests/test_service.py faulted
        with an overrun burst (10+ missed cycles) in window 1 while the worker started;
        waiting for it, none of 45 did in window 1 (one faulted in window 2, 2026-12-17)."""
        ready: asyncio.Future[Any] = asyncio.wrap_future(pool.submit(int))
        # A stop asked meanwhile does not wait for the worker (up to 30 s, longer than
        # systemd's stop timeout).
        stopping: asyncio.Future[Any] = asyncio.ensure_future(self._stopping.wait())
        try:
            done, _ = await asyncio.wait({ready, stopping}, timeout=WORKER_START_TIMEOUT_S,
                                         return_when=asyncio.FIRST_COMPLETED)
            error = ready.exception() if ready in done else None
            if error is not None:
                raise error
            if not done:
                raise TimeoutError(f"not ready after {WORKER_START_TIMEOUT_S:g} s")
        except Exception as exc:  # _tune's fallback handles a worker that cannot start
            log.warning("tuner worker not ready; controlling without waiting for it",
                        error=repr(exc))
        finally:
            stopping.cancel()
            if not ready.done():
                # A worker killed before it answered (replaced, or at exit) would fail it
                # with nobody to see: "Future exception was never retrieved" (review).
                ready.cancel()

    async def _run(self) -> DaemonResult:
        self._aio_loop = asyncio.get_running_loop()
        self._aio_thread = threading.get_ident()
        try:
            if not self.virtual_time:
                tune_for_realtime()
                if self.tuner is not None:
                    self._executor = worker_pool()
                    await self._worker_ready(self._executor)
            await self._supervise()
        finally:
            if self._executor is not None:
                # Always killed: a worker still starting (its import) or running a call
                # nobody will take (hung, or abandoned by a stop) would hold Python's exit,
                # and an idle one loses nothing (found by review). Also when the start-up
                # above raises.
                _end_worker(self._executor)
                self._executor = None
        self.result.best = self._best(refit=True)
        return self.result

    async def _supervise(self) -> None:
        """Run the control loop and the tuner (and any extra task) until the loop stops,
        handling a crashed task (:meth:`_crash`)."""
        if self._initial_deferred and not self.result.interrupted:
            self.loop.propose(await self._next_gains())
        if self._restored is not None and self.guard.fault is self._restored:
            # Said like any fault (log, status, the PLC's flag), once the loop is there.
            self._on_fault(self._restored)
        if self.guard.armed and not self.result.interrupted:
            self.hal.feed.arm()
        control = asyncio.create_task(self.loop.run(), name="fcpd-control")
        tuner = asyncio.create_task(self._tune(), name="fcpd-tuner")
        tasks: list[asyncio.Task[None]] = [control, tuner]
        notify = not self.virtual_time and self.notifier.enabled
        if notify:
            tasks.append(asyncio.create_task(self._supervise_notify(), name="fcpd-notify"))
        tasks.extend(asyncio.create_task(coro, name=name) for name, coro in self._extra_tasks)
        self.watchdog.start()
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            crashed = next((t for t in done if t is not control and t.exception()), None)
            if crashed is None and control in done and control.exception() is not None:
                crashed = control
            if crashed is not None:
                await self._crash(crashed, control, tuner)
            if control not in done:
                # Any other task ending on its own is a bug in it: stop cleanly.
                ended = next(iter(done))
                await self._crash(ended, control, tuner,
                                  RuntimeError("task ended unexpectedly"))
            # The loop has stopped: so does the watchdog (the tuner's last refit may take
            # longer than a dropout). Then the tuner records the last window and ends.
            self.watchdog.stop()
            self.loop.windows.put_nowait(None)
            await asyncio.wait({tuner})
            if not tuner.cancelled() and tuner.exception() is not None:
                # The tuner task failing on the last windows is a crash like any other: the
                # supervisor latches it and keeps what is left (awaiting it here let the raw
                # error out, with the queued windows neither stored nor written).
                await self._crash(tuner, control, tuner)
            self.result.relay = self.loop.relay_result
        finally:
            self.watchdog.stop()
            if notify:
                self.notifier.stopping()
            for task in tasks:
                task.cancel()
                # A task's own error was handled above (the supervisor); here only wait.
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task

    async def _crash(
        self, task: asyncio.Task[None], control: asyncio.Task[None],
        tuner: asyncio.Task[None], error: BaseException | None = None,
    ) -> None:
        """A supervised task died: stop the extruder, latch the fault, keep the windows
        that ended, raise TaskCrashError."""
        exc = error or task.exception()
        assert exc is not None
        name = task.get_name()
        self.guard.trip(FaultKind.TASK_CRASHED, self.hal.clock.now_s(),
                        f"task {name} crashed: {exc!r}", task=name)
        log.error("task crashed; extruder stopped", task=name,
                  exc_info=(type(exc), exc, exc.__traceback__))
        if task is not control:
            self.loop.request_stop()
            with contextlib.suppress(Exception):
                await control
        self.hal.feed.stop()
        # The extruder is stopped; only now is there time to keep what already ended.
        await self._keep_unhandled(tuner)
        self.result.relay = self.loop.relay_result
        raise TaskCrashError(name, exc, self.result) from exc

    async def _keep_unhandled(self, tuner: asyncio.Task[None]) -> None:
        """After a crash: the windows the tuner task had not finished with (those queued,
        the one cut short by the stop, and the one it was handling) still go to the record
        and window handlers, so the trial store and the run folder keep them. The tuner is
        not told: it learns nothing more in this print."""
        if not tuner.done():
            tuner.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await tuner
        writing, self._writing = self._writing, None
        if writing is not None:
            # The handler the cancel interrupted runs on (shielded): its window first.
            done, _ = await asyncio.wait({writing}, timeout=WRITE_AFTER_CRASH_TIMEOUT_S)
            if not done:
                log.error("window handler still busy after the crash; not waited for")
            elif not writing.cancelled() and writing.exception() is not None:
                log.error("window not written after the crash", error=repr(writing.exception()))
        unwritten = [self._unwritten] if self._unwritten is not None else []
        self._unwritten = None
        queue = self.loop.windows
        while not queue.empty():
            rec = queue.get_nowait()
            if rec is None:
                continue
            rec = dataclasses.replace(rec, trace=None)
            self.result.records.append(rec)
            unwritten.append(rec)
            if self._on_record is not None:
                try:
                    self._on_record(rec)  # the recorder's close waits for the commit
                except Exception as exc:
                    log.error("window not stored after the crash", window=rec.index,
                              error=repr(exc))
        if self._on_window is None:
            return
        for rec in unwritten:
            try:
                await self._on_window(self._event(rec, None))
            except Exception as exc:
                log.error("window not written after the crash", window=rec.index,
                          error=repr(exc))

    def add_task(self, name: str, coro: Coroutine[Any, Any, None]) -> None:
        """Run ``coro`` as a supervised task of the daemon (before :meth:`run`)."""
        self._extra_tasks.append((name, coro))


async def run_or_crash(daemon: Daemon) -> tuple[DaemonResult, TaskCrashError | None]:
    """``daemon.run()``, with a :class:`TaskCrashError` handed back beside the result it
    carries instead of raised: the caller writes what was done, then raises it."""
    try:
        return await daemon.run(), None
    except TaskCrashError as exc:
        if exc.result is None:
            raise
        return exc.result, exc
