"""The daemon: both tasks wired over the simulated HAL, on virtual and on real time."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import io
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from fcpd.config import FcpdConfig
from fcpd.daemon import Daemon, DaemonResult, Hal, worker_pool
from fcpd.hal.clock import VirtualClock
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.hal.types import ForceSample, MotionState
from fcpd.loop.control import ControlLoop
from fcpd.loop.gains import Gains
from fcpd.loop.guard import FaultKind
from fcpd.loop.window import WindowAccumulator, WindowRecord
from fcpd.tuner.space import SearchSpace
from fcpd.tuner.tracemodel import WindowTrace
from tests.realtime import REALTIME_GUARD


def test_daemon_leaves_no_task_behind() -> None:

    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0}})

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        result = await Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1).run()
        assert [r.index for r in result.records] == [1, 2, 3]
        assert asyncio.all_tasks() == {asyncio.current_task()}

    asyncio.run(main())


def test_daemon_warns_of_a_first_window_scored_on_the_ramp() -> None:
    def warnings(cfg: FcpdConfig) -> list[str]:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        with capture_logs() as logs:
            Daemon(cfg, hal, virtual_time=True, max_windows=1, seed=1)
        return [e["advice"] for e in logs if e["log_level"] == "warning"]

    short = FcpdConfig().with_overrides({"window": {"warmup_s": 0.1, "settle_s": 0.1},
                                         "tuner": {"initial": "manual"}})
    (advice,) = warnings(short)
    assert advice.startswith("[window] warmup_s + settle_s = 0.2 s is shorter than"
                             " [control] start_ramp_s = 1 s")
    assert warnings(FcpdConfig()) == []


def test_every_snapshot_reader_sees_the_last_minutes_jitter_peak() -> None:
    # Each snapshot used to hand out the peak and reset it: a /healthz probe or a status
    # read between two scrapes erased what Prometheus should have seen.
    cfg = FcpdConfig()
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
    daemon = Daemon(cfg, hal, virtual_time=True, max_windows=1, seed=1)
    clock = printer.clock
    assert isinstance(clock, VirtualClock)
    st = daemon.loop.stats
    st.jitter_max_s = 0.012
    assert daemon.snapshot()["loop"]["jitter_max_s"] == 0.012  # a probe
    assert daemon.snapshot()["loop"]["jitter_max_s"] == 0.012  # the scrape after it
    clock.advance_to(clock.now_s() + 30.0)
    st.jitter_max_s = 0.004  # a smaller peak later does not hide the larger one
    assert daemon.snapshot()["loop"]["jitter_max_s"] == 0.012
    clock.advance_to(clock.now_s() + 31.0)
    assert daemon.snapshot()["loop"]["jitter_max_s"] == 0.004  # the first is 61 s old
    clock.advance_to(clock.now_s() + 61.0)
    assert daemon.snapshot()["loop"]["jitter_max_s"] == 0.0


def test_an_aborted_windows_partial_rmse_is_not_the_last_cost() -> None:
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0}})

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1)
        await daemon.run()
        ok = daemon.result.records[-1]
        assert ok.scored
        # As if the guard had cut the next window short after a few samples.
        daemon.result.records.append(dataclasses.replace(
            ok, index=ok.index + 1, status="aborted", rmse_n=0.001, samples_n=97))
        window = daemon.snapshot()["window"]
        assert window["last"]["status"] == "aborted"
        assert window["last_scored"] == {"index": ok.index, "rmse_n": ok.rmse_n}

    asyncio.run(main())


def _dispositions() -> dict[str, bool]:
    return {name: signal.getsignal(getattr(signal, name)) is signal.SIG_IGN
            for name in ("SIGINT", "SIGTERM", "SIGHUP")}


def test_the_tuners_worker_leaves_every_stop_and_hangup_signal_to_the_daemon() -> None:
    # SIGHUP (a terminal's hangup reaches the whole process group) killed the worker by
    # default, and the tuner fell back to the best controller so far.
    with worker_pool() as pool:
        assert pool.submit(_dispositions).result(timeout=60) == {
            "SIGINT": True, "SIGTERM": True, "SIGHUP": True}


def test_realtime_mode_tunes_with_the_numerics_in_a_worker_process() -> None:
    """On the real clock the GP runs in a worker process while the old gains keep running."""

    cfg = FcpdConfig().with_overrides({
        "window": {"duration_s": 1.0, "settle_s": 0.1, "warmup_s": 0.1},
        "tuner": {"n_initial": 1},  # windows 3 and 4 are GP proposals, from the worker
        "sim": {"realtime": True},
        # About tuning on the real clock: a loaded CI box must not fault it
        # (tests/realtime.py).
        "guard": REALTIME_GUARD,
    })

    sends_s: list[float] = []  # perf_counter of every feed command: one per control tick
    in_flight_s: list[tuple[float, float]] = []  # when each worker proposal was awaited

    class TimedFeed(FeedDrive):
        def __init__(self, inner: FeedDrive) -> None:
            self.inner = inner

        def send(self, q_mm3_s: float, t_s: float) -> None:
            sends_s.append(time.perf_counter())
            self.inner.send(q_mm3_s, t_s)

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True)
        # Ticks through the event loop, as with the serial sensor: in push mode they run in
        # the sensor's thread and would go on even under a fit on the loop.
        printer.push_enabled = False
        hal = Hal(printer.sensor, TimedFeed(printer.feed), printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=False, max_windows=4, seed=1)
        tuner = daemon.tuner
        assert tuner is not None
        ask_async = tuner.ask_async

        async def timed_ask(executor: Executor | None) -> Gains:
            t0 = time.perf_counter()
            gains = await ask_async(executor)  # a design point returns at once
            in_flight_s.append((t0, time.perf_counter()))
            return gains

        tuner.ask_async = timed_ask  # type: ignore[method-assign]
        try:
            result = await daemon.run()
        finally:
            printer.close()
        ok = [r for r in result.records if r.status == "ok"]
        assert [r.index for r in ok] == [1, 2, 3, 4]
        assert tuner.last_suggest_pid not in (None, os.getpid())
        # Each window opens when the previous one has ended (at once for design points,
        # after the worker's answer for GP proposals).
        for a, b in itertools.pairwise(ok):
            assert b.t_start_s >= a.t_end_s - 1e-9
        # The loop kept running while the worker computed: the ticks made while each
        # proposal was awaited, against the ticks its duration holds. Run inline, the fit
        # leaves none (0 of 198, checked by moving it onto the loop). The bound used to be
        # a share of the whole print's ticks, which tested the host: a loaded 2-core CI
        # host missed 683 of 3934 (17 %, 2026-12-20) with the fit in the worker. Here this
        # VM made 177 of 393 under three busy processes on its two cores, so a quarter.
        period_s = 1.0 / cfg.control.rate_hz
        for t0, t1 in in_flight_s:
            made = sum(1 for t in sends_s if t0 <= t <= t1)
            due = (t1 - t0) / period_s
            assert made >= 0.25 * due - 2, (made, due)
        assert max(t1 - t0 for t0, t1 in in_flight_s) > 10 * period_s  # the check had a fit

    asyncio.run(main())


SHORT_WINDOWS = {"window": {"duration_s": 1.0, "settle_s": 0.2, "warmup_s": 0.1}}


def virtual_daemon(cfg: FcpdConfig, max_windows: int) -> Daemon:
    """A daemon on the simulated printer, on virtual time."""
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
    return Daemon(cfg, hal, virtual_time=True, max_windows=max_windows, seed=1)


def test_a_failing_tuner_never_leaves_the_loop_without_a_controller() -> None:
    cfg = FcpdConfig().with_overrides(SHORT_WINDOWS)

    async def main() -> None:
        daemon = virtual_daemon(cfg, max_windows=9)
        tuner = daemon.tuner
        assert tuner is not None
        calls = {"n": 0}
        real_ask = tuner.ask

        def flaky_ask() -> Gains:
            calls["n"] += 1
            if calls["n"] >= 3:
                raise RuntimeError("GP blew up")
            return real_ask()

        tuner.ask = flaky_ask  # type: ignore[method-assign]
        result = await daemon.run()
        ok = [r for r in result.records if r.status == "ok"]
        assert len(ok) == 9  # the print went on
        assert daemon.tuner_failures == 3  # asked three times, then stopped asking
        assert calls["n"] == 2 + 3
        best_early = min(ok[:3], key=lambda r: r.rmse_n).gains
        assert all(r.gains == best_early for r in ok[3:])

    asyncio.run(main())


@pytest.mark.parametrize("bad", [math.nan, -1.0, 50.5])
def test_a_proposal_outside_the_box_is_a_tuner_failure_not_a_crash(bad: float) -> None:
    # A non-finite proposal ended the daemon as a crashed task (the loop refuses it), and
    # one below the box (a negative Kp feeds the force back) or above it was deployed.
    cfg = FcpdConfig().with_overrides(SHORT_WINDOWS)

    async def main() -> None:
        daemon = virtual_daemon(cfg, max_windows=5)
        tuner = daemon.tuner
        assert tuner is not None
        real_ask = tuner.ask
        calls = {"n": 0}

        def wild_ask() -> Gains:
            calls["n"] += 1
            gains = real_ask()
            return Gains(bad, gains.ki, gains.kd, gains.kdd) if calls["n"] == 3 else gains

        tuner.ask = wild_ask  # type: ignore[method-assign]
        result = await daemon.run()
        ok = [r for r in result.records if r.status == "ok"]
        assert len(ok) == 5  # the print went on
        assert daemon.tuner_failures == 0  # counted, then reset by the next good proposal
        assert all(0.0 <= r.gains.kp <= 50.0 for r in ok)
        # Window 4 ran the best controller of the first three instead.
        assert ok[3].gains == min(ok[:3], key=lambda r: r.rmse_n).gains

    asyncio.run(main())


def test_a_window_the_tuner_refuses_does_not_stop_the_print() -> None:
    # tell() raising used to crash the tuner task, which stops the extruder (a proposal
    # rounded just outside its box did it).
    cfg = FcpdConfig().with_overrides(SHORT_WINDOWS)

    async def main() -> None:
        daemon = virtual_daemon(cfg, max_windows=5)
        tuner = daemon.tuner
        assert tuner is not None
        real_tell = tuner.tell
        refused: list[Gains] = []

        def picky_tell(gains: Gains, cost: float, trace: WindowTrace | None = None) -> None:
            if len(refused) == 0 and tuner.n_observations == 2:
                refused.append(gains)
                raise ValueError("gains outside the search box")
            real_tell(gains, cost, trace)

        tuner.tell = picky_tell  # type: ignore[method-assign]
        result = await daemon.run()
        assert [r.index for r in result.records if r.status == "ok"] == [1, 2, 3, 4, 5]
        assert refused and tuner.n_observations == 4
        assert not result.faults
        # The incumbent's index counts the windows told, so the refused one is left out
        # of that list; otherwise the best window and the reduction named the wrong one.
        assert [r.index for r in result.told] == [1, 2, 4, 5]
        best = result.best
        assert best is not None and result.told[best.index].gains == best.gains

    asyncio.run(main())


def test_a_tuner_that_refuses_every_window_is_given_up_after_the_limit() -> None:
    # A proposal that succeeded in between reset the count, so refusals alone never
    # reached MAX_TUNER_FAILURES and the tuner kept proposing its first controller.
    from fcpd.daemon import MAX_TUNER_FAILURES

    cfg = FcpdConfig().with_overrides(SHORT_WINDOWS)

    async def main() -> None:
        daemon = virtual_daemon(cfg, max_windows=7)
        tuner = daemon.tuner
        assert tuner is not None
        asked = {"n": 0}
        real_ask = tuner.ask

        def refuse(gains: Gains, cost: float, trace: WindowTrace | None = None) -> None:
            raise ValueError("no")

        def counting_ask() -> Gains:
            asked["n"] += 1
            return real_ask()

        tuner.tell = refuse  # type: ignore[method-assign]
        tuner.ask = counting_ask  # type: ignore[method-assign]
        result = await daemon.run()
        assert len([r for r in result.records if r.status == "ok"]) == 7
        assert daemon.tuner_failures >= MAX_TUNER_FAILURES
        assert asked["n"] == MAX_TUNER_FAILURES - 1  # then it stopped asking
        assert result.told == []

    asyncio.run(main())


def test_with_earlier_prints_the_first_fit_runs_in_the_worker_not_at_construction(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Daemon.__init__ asked the tuner for its zero-shot pick, a GP fit of 2 s on the event
    # loop of `fcpd run`, with the links already open.
    from fcpd.tuner import bo

    calls: list[int] = []
    real = bo.suggest

    def counting(*args: object, **kwargs: object) -> bo.Suggestion:
        calls.append(os.getpid())
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(bo, "suggest", counting)
    space = SearchSpace(FcpdConfig().tuner.bounds, 0.0)
    prior = [bo.PriorTrial(space.from_unit(x), 0.2, 0.1 + 0.1 * float(x[0]))
             for x in np.random.default_rng(0).random((30, 4))]
    cfg = FcpdConfig().with_overrides({**SHORT_WINDOWS, "sim": {"realtime": True},
                                       "guard": REALTIME_GUARD})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True)
    try:
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=False, max_windows=1, seed=1, prior=prior)
        assert calls == []  # nothing fitted here
        monkeypatch.undo()  # the worker needs the real (picklable) suggest
        result = asyncio.run(daemon.run())
    finally:
        printer.close()
    assert [r.index for r in result.records if r.status == "ok"] == [1]
    tuner = daemon.tuner
    assert tuner is not None and tuner.last_suggest_pid not in (None, os.getpid())


@pytest.mark.parametrize("push", [False, True], ids=["via event loop", "push mode"])
def test_a_stalled_event_loop_never_causes_a_burst_of_stale_commands(push: bool) -> None:
    """Block the event loop for 60 ms on the real clock.

    Via the event loop, samples queue up behind the stall: the loop must then skip to the
    newest and count the gap, not replay 60 stale samples in a burst. In push mode the
    ticks run in the sample thread, so the stall (which releases the GIL) costs nothing."""
    cfg = FcpdConfig()
    late_s: list[float] = []
    sent_s: list[float] = []  # perf_counter of every command
    stall_s: list[float] = []  # the stall's start and end

    class TimedFeed(FeedDrive):
        def __init__(self, inner: FeedDrive) -> None:
            self.inner = inner

        def send(self, q_mm3_s: float, t_s: float) -> None:
            now = time.perf_counter()
            sent_s.append(now)
            if not math.isnan(t_s):
                late_s.append(now - t_s)
            self.inner.send(q_mm3_s, t_s)

    async def main() -> ControlLoop:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True)
        printer.push_enabled = push
        loop = ControlLoop(cfg.control, cfg.window, printer.sensor, TimedFeed(printer.feed),
                           printer.motion, printer.clock, Gains(20, 40, 10, 0),
                           wait_for_gains=False)
        task = asyncio.create_task(loop.run())
        await asyncio.sleep(0.3)
        stall_s.append(time.perf_counter())
        time.sleep(0.060)  # noqa: ASYNC251 - the 60 ms stall of the event loop under test
        stall_s.append(time.perf_counter())
        await asyncio.sleep(0.3)
        loop.request_stop()
        await task
        printer.close()
        return loop

    loop = asyncio.run(main())
    t0, t1 = stall_s
    during = sum(1 for t in sent_s if t0 < t < t1)
    late = sum(1 for x in late_s if x > 0.005)
    # One command is late by the stall; a replay would make ~60 late by 1-60 ms.
    assert late <= 3, late
    if push:
        # The ticks went on through the stall. Counted within it, not over the whole run:
        # a loaded 2-core CI host preempts the sample thread elsewhere too (a whole run's
        # missed cycles were 9 at load average 5, 26 and 50 in CI runs, where a bare thread
        # sleeping to the same deadlines missed 0-57), which a bound on the run's total
        # could not tell from the stall.
        assert during >= 0.25 * (t1 - t0) * cfg.control.rate_hz - 2, (during, t1 - t0)
    else:
        assert during == 0
        assert loop.stats.missed_cycles_n >= 55


def test_request_stop_works_while_the_sensor_has_stalled() -> None:
    cfg = FcpdConfig()
    sent: list[float] = []

    class StalledSensor(ForceSensor):
        period_s = 1e-3

        async def read(self) -> ForceSample:
            await asyncio.Event().wait()  # never returns
            raise AssertionError

    class Feed(FeedDrive):
        def send(self, q_mm3_s: float, t_s: float) -> None:
            sent.append(q_mm3_s)

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        loop = ControlLoop(cfg.control, cfg.window, StalledSensor(), Feed(), printer.motion,
                           printer.clock, Gains(20, 40, 10, 0), wait_for_gains=True)
        task = asyncio.create_task(loop.run())
        await asyncio.sleep(0.01)
        loop.request_stop()
        await asyncio.wait_for(task, timeout=1.0)

    asyncio.run(main())
    assert sent == [0.0]


def test_an_aborted_window_is_told_to_the_tuner_with_the_capped_cost(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dataclasses import replace

    from fcpd.loop.window import WindowAccumulator

    real_finish = WindowAccumulator.finish

    def finish(self: WindowAccumulator, status: str = "ok") -> object:
        rec = real_finish(self, status)  # type: ignore[arg-type]
        return replace(rec, status="aborted") if rec.index == 3 else rec

    monkeypatch.setattr(WindowAccumulator, "finish", finish)
    cfg = FcpdConfig().with_overrides(SHORT_WINDOWS)

    async def main() -> None:
        daemon = virtual_daemon(cfg, max_windows=5)
        result = await daemon.run()
        tuner = daemon.tuner
        assert tuner is not None
        assert [r.status for r in result.records] == ["ok", "ok", "aborted", "ok", "ok"]
        assert tuner.n_observations == 5  # the aborted window was told too
        worst_before = max(r.rmse_n for r in result.records[:2])
        assert tuner._costs[2] == pytest.approx(1.5 * worst_before)

    asyncio.run(main())


def test_a_failing_tick_in_push_mode_stops_the_feed_and_raises() -> None:
    cfg = FcpdConfig()
    sent: list[float] = []

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True)

        class Feed(FeedDrive):
            def send(self, q_mm3_s: float, t_s: float) -> None:
                sent.append(q_mm3_s)
                printer.feed.send(q_mm3_s, t_s)

        class BrokenMotion(MotionMonitor):
            calls = 0

            def state(self) -> MotionState:
                BrokenMotion.calls += 1
                if BrokenMotion.calls > 50:
                    raise OSError("PLC link gone")
                return printer.motion.state()

        loop = ControlLoop(cfg.control, cfg.window.model_copy(update={"warmup_s": 0.0}),
                           printer.sensor, Feed(), BrokenMotion(), printer.clock,
                           Gains(20, 40, 10, 0), wait_for_gains=False)
        try:
            with pytest.raises(RuntimeError, match="control tick failed") as info:
                await asyncio.wait_for(loop.run(), timeout=5.0)
            assert isinstance(info.value.__cause__, OSError)
        finally:
            printer.close()

    asyncio.run(main())
    assert sent[-1] == 0.0
    assert 0.0 in sent[-3:]


class _SpikeOnce(ForceSensor):
    """The simulated sensor, reporting ``force_n`` once in each window of ``windows``
    (a few samples in), as a blob on the nozzle would. (Its link and framing are the
    interface's defaults, as the simulated sensor's are.)"""

    def __init__(self, inner: ForceSensor, windows: set[int], force_n: float) -> None:
        self.inner, self.windows, self.force_n = inner, set(windows), force_n
        self.daemon: Daemon | None = None

    @property
    def period_s(self) -> float:
        return self.inner.period_s

    async def read(self) -> ForceSample:
        s = await self.inner.read()
        loop = self.daemon.loop if self.daemon is not None else None
        if loop is not None and loop.window_open and loop.window_index in self.windows \
                and loop._acc is not None and loop._acc._n > 5:
            self.windows.discard(loop.window_index)
            return dataclasses.replace(s, force_n=self.force_n)
        return s


def test_a_tuner_failure_after_a_fault_never_deploys_the_faulting_gains() -> None:
    # No window complete yet, window 2's controller trips the hard force limit, the
    # operator re-arms, and the next proposal fails (a worker crash): the fallback was the
    # loop's current gains, the ones that had just faulted (found by review).
    cfg = FcpdConfig().with_overrides(SHORT_WINDOWS)
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    sensor = _SpikeOnce(printer.sensor, {1, 2}, 3.0)  # above the 2.5 N hard limit
    hal = Hal(sensor, printer.feed, printer.motion, printer.clock)
    daemon = Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1, stop_on_fault=False)
    sensor.daemon = daemon
    tuner = daemon.tuner
    assert tuner is not None
    real_ask, asks = tuner.ask, {"n": 0}

    def ask() -> Gains:
        asks["n"] += 1
        if asks["n"] == 2:
            raise RuntimeError("a worker crash")
        return real_ask()

    tuner.ask = ask  # type: ignore[method-assign]

    async def rearmer() -> None:
        while True:
            await asyncio.sleep(0)
            if daemon.guard.fault is not None and daemon.loop._pending is not None:
                daemon.rearm()

    daemon.add_task("rearmer", rearmer())
    with capture_logs() as logs:
        result = asyncio.run(daemon.run())
    faulted = result.records[1]
    assert faulted.status == "aborted" and faulted.gains != daemon.loop.last_good_gains
    failed = [e for e in logs if e["event"].startswith("tuner failed")]
    warmup = Gains(**cfg.tuner.first_gains().model_dump())
    assert [e["gains"] for e in failed] == [str(warmup)]
    assert result.records[2].gains == warmup


class _HungExecutor(Executor):
    """A worker that never answers (stopped, swapping)."""

    def __init__(self) -> None:
        self.submitted = 0
        self.asked = asyncio.Event()  # run_in_executor submits on the event loop

    def submit(self, fn: object, /, *args: object, **kwargs: object) -> Future[Any]:
        self.submitted += 1
        self.asked.set()
        return Future()  # never completes

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        pass


def _hung_daemon() -> tuple[Daemon, _HungExecutor]:
    cfg = FcpdConfig().with_overrides({**SHORT_WINDOWS, "tuner": {"n_initial": 1}})
    daemon = virtual_daemon(cfg, max_windows=6)
    hung = _HungExecutor()
    daemon._executor = hung
    return daemon, hung


def test_a_stop_does_not_wait_for_a_hung_tuner_worker() -> None:
    # The tuner task waited on the worker for ever, and the daemon with it: only systemd's
    # SIGKILL ended it, and the interlock then latched an unclean exit (found by review).
    daemon, hung = _hung_daemon()

    async def main() -> float:
        run = asyncio.create_task(daemon.run())
        await hung.asked.wait()
        t0 = time.perf_counter()
        daemon.request_stop()
        await asyncio.wait_for(run, timeout=5.0)
        return time.perf_counter() - t0

    assert asyncio.run(main()) < 2.0
    assert daemon.tuner_failures == 0  # a stop is no failure


def test_a_hung_tuner_worker_is_a_failure_and_is_replaced(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import fcpd.daemon as daemon_module

    monkeypatch.setattr(daemon_module, "ASK_TIMEOUT_S", 0.2)
    replacements: list[ThreadPoolExecutor] = []

    def fresh_pool() -> ThreadPoolExecutor:
        # Only the hung worker's ask is to time out: the new one's real GP steps take up to
        # 0.2 s on a loaded machine (found by review to make this test flaky).
        monkeypatch.setattr(daemon_module, "ASK_TIMEOUT_S", 30.0)
        replacements.append(ThreadPoolExecutor(1))
        return replacements[-1]

    monkeypatch.setattr(daemon_module, "worker_pool", fresh_pool)
    daemon, hung = _hung_daemon()
    with capture_logs() as logs:
        result = asyncio.run(daemon.run())
    for pool in replacements:
        pool.shutdown()
    assert hung.submitted == 1 and len(replacements) == 1
    failed = [e for e in logs if e["event"].startswith("tuner failed")]
    assert len(failed) == 1 and "gave no proposal in 0.2 s" in failed[0]["error"]
    ok = [r for r in result.records if r.status == "ok"]
    assert len(ok) == 6  # the print went on, on the new worker's proposals
    assert daemon.tuner_failures == 0


_HUNG_REAL_WORKER = """
import asyncio, sys, time
import fcpd.daemon as dm
from fcpd.config import FcpdConfig
from fcpd.hal.sim.printer import SimulatedPrinter

mode = sys.argv[1]
if mode == "timeout":
    dm.ASK_TIMEOUT_S = 5.0  # above a new worker's start-up (its import, 1-2 s)
cfg = FcpdConfig().with_overrides({"window": {"duration_s": 1.0, "settle_s": 0.2,
                                              "warmup_s": 0.1}, "tuner": {"n_initial": 1}})
p = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
# "starting": one window (the relay's), so the worker is never asked.
d = dm.Daemon(cfg, dm.Hal(p.sensor, p.feed, p.motion, p.clock), virtual_time=True,
              max_windows=1 if mode == "starting" else 4, seed=1)
d._executor = dm.worker_pool()
if mode == "starting":
    # Stopped while it starts (its import): nothing ever asked it, and a stop must not
    # wait for its start-up calls either.
    import os, signal
    for proc in list(d._executor._processes.values()):
        os.kill(proc.pid, signal.SIGSTOP)
else:
    # Past its start-up, so it ignores SIGTERM as the daemon's worker does when a
    # proposal hangs (still importing, a SIGTERM would have ended it, and the test could
    # not tell).
    d._executor.submit(int).result()
real_ask, hung = d.tuner.ask_async, asyncio.Event()

def ask_async(executor):
    if hung.is_set():
        return real_ask(executor)
    hung.set()  # the first proposal never comes: the worker sleeps
    return asyncio.get_running_loop().run_in_executor(executor, time.sleep, 600)

d.tuner.ask_async = ask_async

async def main():
    run = asyncio.create_task(d.run())
    if mode == "stop":
        await hung.wait()
        await asyncio.sleep(0.5)
        d.request_stop()
    await run

asyncio.run(main())
print("returned", d.tuner_failures, len(d.result.records), flush=True)
"""


@pytest.mark.parametrize("mode", ["stop", "timeout", "starting"])
def test_a_hung_real_worker_never_keeps_the_daemon_from_exiting(mode: str) -> None:
    # The worker ignores SIGTERM, so terminate() left it running, and Python's exit then
    # waited for its call for ever: after a stop during a hung proposal, and after a
    # timeout had replaced the worker (found by review).
    out = subprocess.run([sys.executable, "-c", _HUNG_REAL_WORKER, mode], check=False,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    line = next(x for x in out.stdout.splitlines() if x.startswith("returned"))
    failures, records = line.split()[1:]
    if mode == "starting":
        assert (failures, records) == ("0", "1")  # the worker was never asked
    if mode == "timeout":
        # One failure, then the print went on, on the new worker.
        assert (failures, records) == ("0", "4") and "gave no proposal in 5 s" in out.stdout


def test_a_cancelled_ask_leaves_no_proposal_to_land_later() -> None:
    # _ask_worker cancelled (its task, when the control task crashes) left the ask
    # running, and the Tuner took its proposal after the caller was gone (review).
    class SlowTuner:
        state = "asked"

        answer = asyncio.Event()  # set only after the caller is cancelled

        async def ask_async(self, executor: object) -> Gains:
            try:
                await self.answer.wait()  # the GP step in the worker
            except asyncio.CancelledError:
                self.state = "cancelled"
                raise
            self.state = "accepted"  # Tuner._accept would run here
            return Gains(1, 1, 1, 1)

    async def main() -> str:
        daemon = virtual_daemon(FcpdConfig().with_overrides(SHORT_WINDOWS), max_windows=1)
        slow = SlowTuner()
        caller = asyncio.create_task(daemon._ask_worker(slow, object()))  # type: ignore[arg-type]
        await asyncio.sleep(0.05)
        caller.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await caller
        slow.answer.set()  # the worker's answer arrives after all
        for _ in range(5):
            await asyncio.sleep(0)
        return slow.state

    assert asyncio.run(main()) == "cancelled"


class _BlipAtSwap(_SpikeOnce):
    """A superseded sample's peak above the soft limit on a window's first judged tick
    (one sample lost after the one that opened it, as a late read loses it), once per
    window of ``windows``: what the predecessor left, which the new gains cannot have
    caused. (A jump of force_n itself trips the hard limit's look-ahead instead.)"""

    async def read(self) -> ForceSample:
        s = await self.inner.read()
        loop = self.daemon.loop if self.daemon is not None else None
        if loop is not None and loop.window_open and loop.window_index in self.windows:
            self.windows.discard(loop.window_index)
            s = await self.inner.read()  # the one before was superseded
            return dataclasses.replace(s, peak_n=self.force_n)
        return s


@pytest.mark.parametrize("blips", [{2}, {2, 3}])
def test_an_abort_on_a_window_s_first_tick_is_not_charged_to_its_gains(
        blips: set[int]) -> None:
    # It was told with the capped cost, and the gains could never be the incumbent
    # (found by review). Now the window is partial and its gains run again; an abort on
    # that retry is theirs. (Later aborts stay theirs: tests/test_guard.py's oscillating
    # controller trips 0.3-0.5 s in and is charged.)
    cfg = FcpdConfig().with_overrides(SHORT_WINDOWS)
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    sensor = _BlipAtSwap(printer.sensor, set(blips), 1.2)  # soft limit 1.05 N, hard 2.5 N
    hal = Hal(sensor, printer.feed, printer.motion, printer.clock)
    daemon = Daemon(cfg, hal, virtual_time=True, max_windows=4, seed=1)
    sensor.daemon = daemon
    result = asyncio.run(daemon.run())
    tuner = daemon.tuner
    assert tuner is not None
    recs = result.records
    assert recs[1].status == "partial" and recs[1].extra["abort_reason"] == "soft_force_limit"
    assert recs[2].gains == recs[1].gains  # the same gains, run again
    assert tuner.n_observations == 4  # the partial window is not one of them
    # Each counted once, as what it is: the guard's aborts by reason hold both, the
    # aborted windows only the one charged (a retried one counted in neither summary
    # figure until 2026-12-21, so the two disagreed).
    stats = result.stats
    assert stats.retried_windows_n == 1
    if blips == {2}:
        assert recs[2].status == "ok" and tuner._aborted == []
        assert [r.status for r in recs] == ["ok", "partial", "ok", "ok", "ok"]
        assert stats.aborted_windows_n == 0
    else:
        assert recs[2].status == "aborted" and tuner._aborted == [1]
        assert stats.aborted_windows_n == 1
    assert sum(daemon.guard.aborts_n.values()) == (stats.aborted_windows_n
                                                   + stats.retried_windows_n)
    snap = daemon.snapshot()
    assert snap["window"]["retried"] == 1
    assert snap["window"]["aborted"] == stats.aborted_windows_n


class _PeakAt(_SpikeOnce):
    """A sample ``k`` after the one that opened window 2 carries a peak of ``force_n``."""

    def __init__(self, inner: ForceSensor, k: int, force_n: float) -> None:
        super().__init__(inner, {2}, force_n)
        self.k = k

    async def read(self) -> ForceSample:
        s = await self.inner.read()
        loop = self.daemon.loop if self.daemon is not None else None
        if (loop is not None and loop.window_open and loop.window_index in self.windows
                and s.seq - loop._open_seq == self.k):
            self.windows.discard(loop.window_index)
            return dataclasses.replace(s, peak_n=self.force_n)
        return s


def _peak_at(k: int, force_n: float) -> tuple[list[WindowRecord], Daemon]:
    cfg = FcpdConfig().with_overrides(SHORT_WINDOWS)
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    sensor = _PeakAt(printer.sensor, k, force_n)
    hal = Hal(sensor, printer.feed, printer.motion, printer.clock)
    daemon = Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1)
    sensor.daemon = daemon
    return asyncio.run(daemon.run()).records, daemon


@pytest.mark.parametrize(("k", "charged"), [(2, False), (6, False), (10, False),
                                            (11, True), (30, True)])
def test_an_abort_within_the_dead_time_is_not_charged_and_one_after_it_is(
        k: int, charged: bool) -> None:
    # Only 2 samples were excused whatever the dead time: the simulated plant's force does
    # not show a new controller for 7 samples, and an abort 3-7 samples in was charged
    # to gains whose commands had not reached it (a review, 2026-12-21). [guard]
    # dead_time_s = 0.01 s is 10 samples at 1 kHz.
    recs, daemon = _peak_at(k, 1.2)  # above the soft limit (1.05 N), below the hard
    assert recs[1].extra["abort_reason"] == "soft_force_limit"
    assert recs[1].status == ("aborted" if charged else "partial")
    assert bool(recs[1].extra.get("retried")) is not charged
    tuner = daemon.tuner
    assert tuner is not None and (tuner._aborted == [1]) is charged


def test_a_hard_limit_within_the_dead_time_is_not_charged_to_the_new_gains() -> None:
    # The fault path charged a hard limit on the window's first samples to its gains
    # (aborted, capped cost) where the abort path retried them (a review, 2026-12-21).
    recs, daemon = _peak_at(5, 3.0)  # above the 2.5 N hard limit: a latched fault
    assert daemon.guard is not None and daemon.guard.fault is not None
    assert daemon.guard.fault.kind is FaultKind.HARD_FORCE_LIMIT
    assert recs[1].status == "partial" and recs[1].extra["fault"] == "hard_force_limit"
    assert recs[1].extra["retried"] is True
    assert daemon.tuner is not None and daemon.tuner._aborted == []
    recs, daemon = _peak_at(30, 3.0)  # well after it: the gains' own
    assert recs[1].status == "aborted" and "retried" not in recs[1].extra


def test_the_same_gains_run_again_later_are_excused_on_their_first_tick_again() -> None:
    # The gate was "once per gains, ever": gains proposed again later (the fallback, a
    # print without the tuner, a repeat) were charged the capped cost (review of the fix).
    cfg = FcpdConfig().with_overrides({**SHORT_WINDOWS, "tuner": {"enabled": False}})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    sensor = _BlipAtSwap(printer.sensor, {2, 4}, 1.2)
    hal = Hal(sensor, printer.feed, printer.motion, printer.clock)
    daemon = Daemon(cfg, hal, virtual_time=True, max_windows=4, seed=1)
    sensor.daemon = daemon
    result = asyncio.run(daemon.run())
    assert [r.status for r in result.records] == ["ok", "partial", "ok", "partial", "ok", "ok"]
    assert result.stats.retried_windows_n == 2 and result.stats.aborted_windows_n == 0
    # The summary says so, and counts no aborted window.
    from fcpd.simulate import Display, summarise

    summary = summarise(result, cfg, 0.0)
    assert summary["retried_windows"] == 2 and summary["aborted_windows"] == 0
    out = io.StringIO()
    Display(out, 4).summary(summary, Path("run"))
    text = out.getvalue()
    assert "Retried windows      2 (ended by the guard on their first samples" in text
    assert "Aborted windows" not in text


def test_an_aborted_window_with_nothing_scored_shows_no_nan_and_counts_in_the_plan() -> None:
    # The live line said "RMSE nan N", and "Interrupted after N of P" and "Windows N"
    # left aborted windows out of a plan that counts them (a review, 2026-12-21).
    from fcpd.daemon import WindowEvent
    from fcpd.simulate import Display, summarise

    cfg = FcpdConfig().with_overrides(SHORT_WINDOWS)
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    sensor = _PeakAt(printer.sensor, 30, 1.2)  # aborted 30 ms in: before its settle time
    hal = Hal(sensor, printer.feed, printer.motion, printer.clock)
    daemon = Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1)
    sensor.daemon = daemon
    result = asyncio.run(daemon.run())
    aborted = result.records[1]
    assert aborted.status == "aborted" and math.isnan(aborted.rmse_n)
    out = io.StringIO()
    display = Display(out, 3)
    display.window(WindowEvent(aborted, None, None))
    assert "nan" not in out.getvalue() and "RMSE    —" in out.getvalue()
    summary = summarise(result, cfg, 0.0, windows_planned=3)
    summary["interrupted"] = True  # as if stopped here
    display.summary(summary, Path("run"))
    text = out.getvalue()
    assert "Interrupted after 3 of 3 windows." in text
    assert "Windows              2 scored, 1 aborted" in text


def test_the_daemon_tells_each_window_with_its_trace_and_keeps_it_out_of_the_records(
) -> None:
    # The trace model (fcpd.tuner.tracemodel) learns from every window's series: the
    # daemon keeps them and tells them, and the run folder's records stay as they were.
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0, "settle_s": 0.5,
                                                  "warmup_s": 1.5},
                                       "tuner": {"initial": "manual"}})
    told: list[WindowTrace | None] = []

    async def main() -> DaemonResult:
        daemon = virtual_daemon(cfg, max_windows=5)
        tuner = daemon.tuner
        assert tuner is not None and daemon.loop.keep_traces
        real_tell = tuner.tell

        def spy(gains: Gains, cost: float, trace: WindowTrace | None = None) -> None:
            told.append(trace)
            real_tell(gains, cost, trace)

        tuner.tell = spy  # type: ignore[method-assign]
        result = await daemon.run()
        assert tuner.trace_model_on
        return result

    result = asyncio.run(main())
    assert len(told) == 5 and all(t is not None for t in told)
    rec, trace = result.records[0], told[0]
    assert trace is not None and len(trace.force_n) == 2000 and trace.score_from == 500
    # The series is what the window scored: its RMSE from the settle time on.
    e = rec.reference_n - trace.force_n[trace.score_from:]
    assert math.sqrt(float(np.mean(e * e))) == pytest.approx(rec.rmse_n, rel=1e-12)
    assert np.mean(trace.feed_mm3_s[500:]) == pytest.approx(rec.feed_mean_mm3_s, rel=1e-12)
    assert np.mean(trace.head_speed_mm_s[500:]) == pytest.approx(rec.head_speed_mean_mm_s,
                                                                 rel=1e-12)
    assert "trace" not in rec.as_dict()
    json.dumps(rec.as_dict())  # plain data still
    # The records the run keeps (for its whole length: a service's is endless) hold no
    # series; 240 kB a window on them grew without bound (a review).
    assert all(r.trace is None for r in result.records)


def test_no_trace_is_kept_on_the_ramp_or_with_the_trace_model_off() -> None:
    # A window opened while the reference still ramps is replayed against the wrong F_r.
    ramp = FcpdConfig().with_overrides({"window": {"duration_s": 1.0, "settle_s": 0.2,
                                                   "warmup_s": 0.1},
                                        "tuner": {"initial": "manual"}})
    def told(cfg: FcpdConfig, windows: int) -> list[bool]:
        daemon = virtual_daemon(cfg, max_windows=windows)
        tuner = daemon.tuner
        assert tuner is not None
        real_tell, seen = tuner.tell, []

        def spy(gains: Gains, cost: float, trace: WindowTrace | None = None) -> None:
            seen.append(trace is not None)
            real_tell(gains, cost, trace)

        tuner.tell = spy  # type: ignore[method-assign]
        asyncio.run(daemon.run())
        return seen

    assert told(ramp, 3) == [False, True, True]
    off = ramp.with_overrides({"tuner": {"initial": "manual", "trace_model": False}})
    assert not virtual_daemon(off, max_windows=2).loop.keep_traces
    assert told(off, 2) == [False, False]


def test_a_window_with_a_missed_sample_keeps_no_series() -> None:
    # The replay steps one control period a row: a gap would shift every lag after it.
    def window(missed: int) -> WindowRecord:
        acc = WindowAccumulator(1, Gains(5, 10, 0, 0), 0.3, 0.0, 0.1, 0.02, 0.001,
                                keep_series=True)
        for k in range(100):
            acc.add(k * 0.001, 0.3, 1.0, 50.0, True, 0)
        acc.missed_cycles_n = missed
        return acc.finish()

    kept = window(0).trace
    assert kept is not None and len(kept.force_n) == 100 and kept.score_from == 20
    assert window(1).trace is None
