"""The guard's watchdog: runs the checks for things that fail to happen.

A sensor dropout produces no sample, so no tick can notice it. On real time a thread sleeps
to the moment the next check is due (the dropout deadline moves with every sample, so it
wakes about once per ``dropout_periods``), takes the tick lock so it never races a tick,
and runs :meth:`ControlLoop.watch`, which stops the feed at once on a fault. On virtual
time the virtual clock calls the same check each time it advances, so a simulated dropout
is caught at the same simulated instant as a real one would be.
"""

from __future__ import annotations

import threading

import structlog

from fcpd.hal.clock import Clock, VirtualClock
from fcpd.loop.control import ControlLoop
from fcpd.rt import TIMER_SLACK_NS, set_thread_fifo, set_thread_timer_slack

log = structlog.get_logger("fcpd.watchdog")

# Checks that are not deadline-driven (motion freshness, link state, bad frames) run at
# least this often.
MAX_CHECK_INTERVAL_S = 0.02
# On virtual time: advances (sample periods) between the slow checks.
SLOW_EVERY_N = 10


class Watchdog:
    """Calls ``loop.watch`` when due, from a thread (real time) or the virtual clock."""

    def __init__(self, loop: ControlLoop, clock: Clock) -> None:
        self.loop = loop
        self.clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._n = 0

    def start(self) -> None:
        guard = self.loop.guard
        if guard is None:
            return
        if isinstance(self.clock, VirtualClock):
            self._n = 0
            self.clock.listener = self._on_advance
            return
        self._thread = threading.Thread(target=self._run, name="fcpd-guard", daemon=True)
        self._thread.start()

    def _on_advance(self, now_s: float) -> None:
        # The dropout check on every advance (it is two comparisons); the checks that read
        # the motion state and the links every SLOW_EVERY_N advances.
        self._n += 1
        slow = self._n >= SLOW_EVERY_N
        if slow:
            self._n = 0
        self.loop.watch(now_s, slow=slow)

    def _run(self) -> None:
        set_thread_timer_slack(TIMER_SLACK_NS)
        # The watchdog is as time-critical as the tick: same real-time priority, if any.
        if self.loop.control.rt_priority:
            set_thread_fifo(self.loop.control.rt_priority)
        loop, guard, clock = self.loop, self.loop.guard, self.clock
        assert guard is not None
        period_s = loop.sensor.period_s
        dropout_s = (guard.cfg.dropout_periods + 0.5) * period_s
        lock = loop.tick_lock
        while not self._stop.is_set():
            now = clock.now_s()
            last = guard.last_arrival_s
            due = now + MAX_CHECK_INTERVAL_S
            if last is not None:
                # Just after the dropout deadline, so one wake-up decides it.
                due = min(due, last + dropout_s + 0.05 * period_s)
            wait_s = max(due - now, 0.25 * period_s)
            if self._stop.wait(wait_s):
                return
            # A tick holding the lock means samples are arriving: nothing to check now ...
            if lock.acquire(timeout=period_s):
                try:
                    loop.watch(clock.now_s())
                except Exception:  # the watchdog must outlive any one bad check
                    log.exception("guard check failed")
                finally:
                    lock.release()
                continue
            # ... unless the tick has held it past the dropout deadline: it is hung, and its
            # last command stays in force. The dropout check runs without the lock (the
            # latch has its own, and the feed's stop is safe from any thread; it trips only
            # past the deadline); before, it was skipped for as long as the tick hung
            # (300 ms seen), the fault coming only after it.
            try:
                loop.watch(clock.now_s(), slow=False)
            except Exception:
                log.exception("guard check failed")

    def stop(self) -> None:
        self._stop.set()
        if isinstance(self.clock, VirtualClock) and self.clock.listener == self._on_advance:
            self.clock.listener = None
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
