"""The safety guard, one test per row of docs/safety.md, on a stepped clock.

Unit tests drive :class:`Guard` sample by sample; loop tests run the control loop on the
simulated printer (virtual time) with injected hardware faults and check what reached the
feed drive, and when.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import random
from collections.abc import Callable
from typing import Any

import pytest

from fcpd.config import FcpdConfig, GuardConfig
from fcpd.daemon import Daemon, Hal
from fcpd.hal.clock import VirtualClock
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor
from fcpd.hal.sim.faults import FaultyMotion, FaultySensor, InjectedFault
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.hal.types import ForceSample
from fcpd.loop.control import ControlLoop
from fcpd.loop.gains import Gains
from fcpd.loop.guard import AbortReason, Fault, FaultKind, Guard, GuardState
from fcpd.loop.watchdog import Watchdog
from tests.test_loop import run_with_tuner

P = 1e-3  # sample period of these tests (1 kHz)
REF = 0.3


def _guard(**overrides: float | int | bool) -> tuple[Guard, list[Fault]]:
    faults: list[Fault] = []
    g = Guard(GuardConfig(**overrides), REF, P, on_fault=faults.append)
    return g, faults


def _feed(g: Guard, n: int, force_n: float = REF, start: int = 1) -> None:
    for seq in range(start, start + n):
        # A little deterministic noise so the frozen detector does not fire.
        g.check_sample(seq * P, seq, force_n + 1e-4 * ((seq * 7919) % 13 - 6))


# -- unit: each detector ---------------------------------------------------------------
def test_dropout_is_detected_within_three_periods_of_the_first_missing_sample() -> None:
    g, faults = _guard()
    _feed(g, 100)
    last_s = 100 * P
    first_missing_s = last_s + P
    t = last_s
    while not faults:
        t += P / 10  # the watchdog's clock, finer than a period
        g.poll(t)
    assert faults[0].kind is FaultKind.SENSOR_DROPOUT
    assert t - first_missing_s <= 3 * P
    # ... but not on ordinary jitter: half a period late is not a dropout.
    g2, faults2 = _guard()
    _feed(g2, 100)
    g2.poll(last_s + 3.4 * P)
    assert not faults2


def test_frozen_value_and_frozen_counter_are_faults() -> None:
    g, faults = _guard(frozen_samples=50)
    _feed(g, 10)
    for seq in range(11, 11 + 49):
        g.check_sample(seq * P, seq, 0.31234)
    assert not faults  # 49 identical values: still fine
    g.check_sample(60 * P, 60, 0.31234)
    assert [f.kind for f in faults] == [FaultKind.SENSOR_FROZEN]

    g, faults = _guard()
    _feed(g, 10)
    g.check_sample(11 * P, 10, 0.3)  # the sensor's counter did not advance
    assert [f.kind for f in faults] == [FaultKind.SENSOR_FROZEN]


def test_bad_frames_link_loss_and_stale_motion_are_faults() -> None:
    for kwargs, kind in (
        ({"bad_frames_in_row": 20}, FaultKind.SENSOR_BAD_FRAMES),
        ({"links_down": ("feed",)}, FaultKind.LINK_LOST),
        ({"motion_t_s": 0.1 * P}, FaultKind.PLC_LOST),
    ):
        g, faults = _guard()
        _feed(g, 300)
        g.poll(300 * P, bad_frames_in_row=19, motion_t_s=300 * P - 0.17)
        assert not faults
        g.poll(300.5 * P, **kwargs)
        assert [f.kind for f in faults] == [kind]


def test_a_non_finite_force_is_a_fault_and_non_finite_gains_are_refused() -> None:
    for bad in (math.nan, math.inf, -math.inf):
        g, faults = _guard()
        _feed(g, 10)
        g.check_sample(11 * P, 11, bad)  # every limit compares False with NaN
        assert [f.kind for f in faults] == [FaultKind.SENSOR_BAD_FRAMES]
        assert "non-finite force" in faults[0].message
    cfg = FcpdConfig()
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    loop = ControlLoop(cfg.control, cfg.window, printer.sensor, printer.feed, printer.motion,
                       printer.clock, Gains(20, 40, 10, 0), wait_for_gains=False)
    with pytest.raises(ValueError, match="gains must be finite"):
        loop.propose(Gains(20, math.nan, 10, 0))
    loop.propose(Gains(20, 40, 10, 0))


@pytest.mark.parametrize("absurd_n", [-1e306, 26.0, -26.0, 1e306])
def test_a_force_beyond_the_sensor_s_range_is_a_sensor_fault_not_the_gains(
        absurd_n: float) -> None:
    # Finite, so it passed the decoders: the look-ahead read the jump back from -1e306 as
    # a rise and latched the hard limit at 0.3 N, charged to the gains (a review).
    g, faults = _guard()  # range: 10 x the 2.5 N hard limit
    _feed(g, 10)
    g.check_sample(11 * P, 11, absurd_n)
    assert [f.kind for f in faults] == [FaultKind.SENSOR_BAD_FRAMES]
    assert "beyond what the sensor can measure (±25 N" in faults[0].message
    g, faults = _guard()
    _feed(g, 10)
    g.check_sample(11 * P, 11, -24.0)  # inside the range: not a sensor fault
    assert FaultKind.SENSOR_BAD_FRAMES not in [f.kind for f in faults]


def test_a_superseded_sample_beyond_the_range_is_a_sensor_fault_too() -> None:
    # Only the newest sample's force was checked: 30 N in a superseded one was latched as
    # the gains' hard-limit fault (a review of the fix, 2026-12-21).
    g, faults = _guard()
    _feed(g, 10)
    g.check_sample(11 * P, 11, 0.3, peak_n=30.0)
    assert [f.kind for f in faults] == [FaultKind.SENSOR_BAD_FRAMES]


def test_a_faulted_guard_counts_no_fault_per_bad_sample() -> None:
    # One second of a stuck -1e306 counted 1000 faults in fcpd_faults_total, which says
    # "faults latched" (a review of the fix).
    g, faults = _guard()
    _feed(g, 10)
    for seq in range(11, 1011):
        g.check_sample(seq * P, seq, -1e306 if seq % 2 else math.nan)
    assert len(faults) == 1 and g.faults_n == {"sensor_bad_frames": 1}


def test_frames_that_repeat_the_counter_through_a_silence_are_a_frozen_sensor() -> None:
    g, faults = _guard()
    _feed(g, 100)
    g.poll(100 * P + 4 * P, frozen_in_row=4)  # a frame a period, each dropped
    assert [f.kind for f in faults] == [FaultKind.SENSOR_FROZEN]
    assert "4 frames in a row with the same counter" in faults[0].message
    g, faults = _guard()
    _feed(g, 100)
    g.poll(100 * P + 4 * P, frozen_in_row=1)  # one such frame before the cable was cut
    assert [f.kind for f in faults] == [FaultKind.SENSOR_DROPOUT]


def test_a_sensor_silent_from_the_start_is_a_dropout_after_the_start_up_allowance() -> None:
    # A dropout counted from the last sample, so one that never sent any was never one.
    from fcpd.loop.guard import FIRST_SAMPLE_TIMEOUT_S

    g, faults = _guard()
    start_s = 5.0  # the loop's clock need not start at 0
    for i in range(100):  # polls up to the allowance: no fault
        g.poll(start_s + i * FIRST_SAMPLE_TIMEOUT_S / 100)
    g.poll(start_s + FIRST_SAMPLE_TIMEOUT_S)
    assert not faults
    g.poll(start_s + FIRST_SAMPLE_TIMEOUT_S + 0.01)
    assert [f.kind for f in faults] == [FaultKind.SENSOR_DROPOUT]


def test_silence_is_bad_frames_only_while_corrupt_frames_keep_coming() -> None:
    # One corrupt frame and then nothing (a cable cut): a dropout. Corrupt frames
    # arriving all through the silence: bad frames.
    for bad_n, kind in ((1, FaultKind.SENSOR_DROPOUT), (3, FaultKind.SENSOR_BAD_FRAMES)):
        g, faults = _guard()
        _feed(g, 100)
        t = 100 * P
        while not faults:
            t += P / 10
            g.poll(t, bad_frames_in_row=bad_n)
        assert [f.kind for f in faults] == [kind]


def test_the_peak_of_superseded_samples_meets_the_soft_and_hard_limits() -> None:
    g, faults = _guard(hard_limit_n=2.5, soft_limit_factor=2.0)  # soft 0.6 N
    _feed(g, 100)
    assert g.check_sample(101 * P, 101, REF, peak_n=0.5) is None
    assert g.check_sample(102 * P, 102, REF, peak_n=0.7) is AbortReason.SOFT_FORCE_LIMIT
    assert not faults
    g.check_sample(103 * P, 103, REF, peak_n=3.0)
    assert [f.kind for f in faults] == [FaultKind.HARD_FORCE_LIMIT]
    assert "together with a newer one" in faults[0].message


def test_an_overrun_burst_is_a_fault_but_a_few_missed_cycles_are_not() -> None:
    g, faults = _guard(overrun_burst_cycles=10)
    _feed(g, 10)
    g.check_sample(20 * P, 20, REF)  # 9 missed
    assert not faults
    g.check_sample(31 * P, 31, REF)  # 10 missed in one gap
    assert [f.kind for f in faults] == [FaultKind.LOOP_OVERRUN]


def test_hard_limit_trips_early_by_the_rise_still_to_come() -> None:
    g, faults = _guard(hard_limit_n=1.0, lookahead_s=0.01, soft_limit_factor=3.0)
    # A ramp at 50 N/s from rest: with 10 ms of look-ahead it trips near 1.0 - 0.5 = 0.5 N,
    # a little later while the 5 ms slope filter catches up with the ramp.
    seq = 0
    f = 0.0
    while not faults:
        seq += 1
        f = 0.2 + 50.0 * seq * P
        g.check_sample(seq * P, seq, f)
    assert faults[0].kind is FaultKind.HARD_FORCE_LIMIT
    assert 0.5 <= f <= 0.7
    assert g.state is GuardState.FAULTED


def test_soft_limit_and_oscillation_end_the_window_without_a_fault() -> None:
    g, faults = _guard(soft_limit_factor=3.0)
    _feed(g, 100)
    assert g.check_sample(101 * P, 101, 0.95) is AbortReason.SOFT_FORCE_LIMIT
    assert not faults and g.armed

    # A 30 Hz oscillation of 1.5 x the threshold RMS must be flagged within 0.5 s.
    g, faults = _guard(oscillation_rms_factor=1.0, oscillation_window_s=0.25)
    _feed(g, 500)
    amplitude = 1.5 * math.sqrt(2) * REF
    reason = None
    seq = 500
    while reason is None and seq < 2000:
        seq += 1
        t = seq * P
        reason = g.check_sample(t, seq, max(0.0, REF + amplitude * math.sin(2 * math.pi * 30 * t)))
    assert reason is AbortReason.OSCILLATION
    assert (seq - 500) * P <= 0.5
    assert not faults

    # The worst limit cycle in the paper's box (0.71 x F_r RMS) is not flagged.
    g, _ = _guard()
    _feed(g, 500)
    amplitude = 0.71 * math.sqrt(2) * REF
    reasons = {g.check_sample(s * P, s, REF + amplitude * math.sin(2 * math.pi * 32 * s * P))
               for s in range(501, 3500)}
    assert reasons == {None}


def test_faults_latch_log_once_and_rearm_only_when_the_cause_is_gone() -> None:
    g, faults = _guard()
    _feed(g, 100)
    g.poll(110 * P)  # dropout
    g.poll(120 * P)
    g.check_sample(121 * P, 101, 5.0)  # a hard-limit value while faulted
    assert len(faults) == 1 and g.state is GuardState.FAULTED
    assert g.rearm(130 * P) == "no force samples are arriving"
    _feed(g, 10, start=200)  # samples again, but the 5 N one is still recent
    assert g.rearm(209.5 * P) == "the force (5.000 N) is above the soft limit 1.050 N"
    _feed(g, 20, start=210)
    assert g.rearm(229.5 * P) is None
    assert g.armed and g.fault is None


def test_start_disarmed_when_configured() -> None:
    g, _ = _guard(arm_on_start=False)
    assert g.state is GuardState.DISARMED
    _feed(g, 10)
    assert g.rearm(10 * P) is None and g.armed


# -- the loop on the simulated printer ----------------------------------------------------
class TapFeed(FeedDrive):
    """Passes commands to the printer and records (virtual time, command, true force)."""

    def __init__(self, printer: SimulatedPrinter) -> None:
        self.p = printer
        self.log: list[tuple[float, float]] = []
        self.max_true_force_n = 0.0

    def send(self, q_mm3_s: float, t_s: float) -> None:
        self.p.feed.send(q_mm3_s, t_s)
        self.log.append((self.p.clock.now_s(), q_mm3_s))
        self.max_true_force_n = max(self.max_true_force_n, self.p.plant.force_n)


def _loop(cfg: FcpdConfig, printer: SimulatedPrinter, inject: list[InjectedFault],
          gains: Gains, feed: FeedDrive) -> tuple[ControlLoop, Watchdog, list[Fault]]:
    sensor = FaultySensor(printer.sensor, inject)
    motion = FaultyMotion(printer.motion, inject, lambda: sensor.t0_s)
    faults: list[Fault] = []
    guard = Guard(cfg.guard, cfg.control.reference_n, printer.period_s)
    loop = ControlLoop(cfg.control, cfg.window, sensor, feed, motion, printer.clock, gains,
                       wait_for_gains=False, guard=guard)
    loop.fault_listeners.append(faults.append)
    loop.fault_listeners.append(lambda f: loop.request_stop())
    return loop, Watchdog(loop, printer.clock), faults


def _run_loop(loop: ControlLoop, watchdog: Watchdog, timeout_s: float = 30.0) -> None:
    async def main() -> None:
        watchdog.start()
        try:
            await asyncio.wait_for(loop.run(), timeout_s)
        finally:
            watchdog.stop()
    asyncio.run(main())


@pytest.mark.parametrize("kind", ["dropout", "frozen", "plc", "overrun"])
def test_injected_faults_stop_the_feed(kind: str) -> None:
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0, "warmup_s": 0.5}})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    feed = TapFeed(printer)
    loop, watchdog, faults = _loop(cfg, printer, [InjectedFault(kind, 1.5)],
                                   Gains(10, 20, 10, 10), feed)
    _run_loop(loop, watchdog)
    expected = {"dropout": FaultKind.SENSOR_DROPOUT, "frozen": FaultKind.SENSOR_FROZEN,
                "plc": FaultKind.PLC_LOST, "overrun": FaultKind.LOOP_OVERRUN}[kind]
    assert [f.kind for f in faults] == [expected]
    t_fault = faults[0].t_s
    assert isinstance(loop.sensor, FaultySensor)
    # The first sample the fault withheld or spoilt (the PLC fault spoils motion only).
    t0 = loop.sensor.t0_s
    onset = loop.sensor.onset_s if kind != "plc" else (t0 + 1.5 if t0 is not None else None)
    assert onset is not None and abs(onset - 1.5) < 2 * printer.period_s
    # Every command after the fault is zero, the first of them sent at the fault itself.
    after = [(t, u) for t, u in feed.log if t >= t_fault]
    assert after and all(u == 0.0 for _, u in after)
    assert after[0][0] - t_fault <= printer.period_s
    if kind == "dropout":
        # Detected within 3 periods of the first missing sample.
        assert t_fault - onset <= 3 * printer.period_s + 1e-9
    if kind == "plc":
        # Within the design's 200 ms of the last motion update (210 ms with a timeout of
        # 0.2 s and the 10-sample check: a review, 2026-12-21).
        assert t_fault - onset <= 0.2 + 1e-9
    if kind == "frozen":
        assert t_fault - onset <= cfg.guard.frozen_samples * printer.period_s + 1e-9


def test_hard_limit_is_never_exceeded_over_random_and_runaway_controllers() -> None:
    """True plant force, every tick, for controllers from the box and far outside it."""
    rng = random.Random(7)
    cases = [(ref, Gains(0, 0, 0, 0)) for ref in (0.1, 0.3, 0.5)]
    cases += [(rng.choice([0.1, 0.2, 0.3, 0.4, 0.5]),
               Gains(rng.uniform(0, 200), rng.uniform(0, 200), rng.uniform(0, 300),
                     rng.uniform(0, 300))) for _ in range(12)]
    worst = 0.0
    for i, (ref, gains) in enumerate(cases):
        # Half the cases with the soft limit just under the hard one, so the hard trip
        # is what has to hold the line.
        soft = 3.5 if i % 2 == 0 else 0.99 * 2.5 / ref
        cfg = FcpdConfig().with_overrides({
            "control": {"reference_n": ref},
            "window": {"duration_s": 3.0, "warmup_s": 1.0},
            "guard": {"soft_limit_factor": soft},
            "sim": {"seed": i},
        })
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        feed = TapFeed(printer)
        loop, watchdog, _ = _loop(cfg, printer, [], gains, feed)
        loop.max_windows = 1
        _run_loop(loop, watchdog)
        assert feed.max_true_force_n < cfg.guard.hard_limit_n, (ref, gains)
        worst = max(worst, feed.max_true_force_n / cfg.guard.hard_limit_n)
    assert worst > 0.3  # the cases did push the force up (the test can fail)


def test_an_oscillating_controller_loses_its_window_and_the_last_good_gains_return() -> None:
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0, "warmup_s": 1.0},
                                       "guard": {"oscillation_rms_factor": 0.3}})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    feed = TapFeed(printer)
    manual = Gains(10, 20, 10, 10)
    sensor = printer.sensor
    guard = Guard(cfg.guard, cfg.control.reference_n, printer.period_s)
    loop = ControlLoop(cfg.control, cfg.window, sensor, feed, printer.motion, printer.clock,
                       Gains(50, 50, 0, 0), wait_for_gains=False, guard=guard,
                       warmup_gains=manual, max_windows=1)

    async def main() -> None:
        await loop.run()
    asyncio.run(main())
    rec = loop.windows.get_nowait()
    assert rec is not None and rec.status == "aborted"
    assert rec.extra["abort_reason"] == "oscillation"
    assert rec.t_end_s - rec.t_start_s <= 0.5
    assert loop.gains == manual  # the last good gains are back
    # An abort is not a fault; the loop's own stop leaves the guard disarmed, not faulted.
    assert guard.fault is None and guard.state is GuardState.DISARMED


def test_a_fault_ends_a_simulation_and_its_window_is_kept_unscored() -> None:
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0}})

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        sensor = FaultySensor(printer.sensor, [InjectedFault("dropout", 5.0)])
        hal = Hal(sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=10, seed=1)
        result = await daemon.run()
        assert [f.kind for f in result.faults] == [FaultKind.SENSOR_DROPOUT]
        assert [r.status for r in result.records] == ["ok", "partial"]
        assert result.records[-1].extra["fault"] == "sensor_dropout"
        assert printer.command_mm3_s == 0.0
        assert asyncio.all_tasks() == {asyncio.current_task()}

    asyncio.run(main())


def test_rearm_resumes_control_after_the_sensor_returns() -> None:
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 1.0, "settle_s": 0.2,
                                                  "warmup_s": 0.2}})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    feed = TapFeed(printer)
    loop, watchdog, faults = _loop(cfg, printer, [InjectedFault("dropout", 1.0, 0.5)],
                                   Gains(10, 20, 10, 10), feed)
    loop.fault_listeners.pop()  # keep running after the fault
    refused: list[str | None] = []
    armed: list[bool] = []

    async def until(cond: Callable[[], bool]) -> None:
        while not cond():  # noqa: ASYNC110 - polls state other tasks change on virtual time
            await asyncio.sleep(0)

    async def main() -> None:
        watchdog.start()
        task = asyncio.create_task(loop.run())
        await until(lambda: bool(faults))
        refused.append(loop.rearm())  # still silent
        await until(lambda: printer.clock.now_s() >= 1.6)
        refused.append(loop.rearm())
        # The interrupted window, tried again, completes.
        await until(lambda: loop.stats.windows_n >= 1)
        assert loop.guard is not None
        armed.append(loop.guard.armed)
        loop.request_stop()
        await task
        watchdog.stop()

    asyncio.run(main())
    assert refused == ["no force samples are arriving", None]
    assert armed == [True]
    assert any(u > 0 for t, u in feed.log if t > 1.7)


def test_virtual_clock_listener_is_removed_on_stop() -> None:
    clock = VirtualClock()
    cfg = FcpdConfig()
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    loop, _, _ = _loop(cfg, printer, [], Gains(1, 1, 0, 0), TapFeed(printer))
    wd = Watchdog(loop, clock)
    wd.start()
    assert clock.listener is not None
    wd.stop()
    assert clock.listener is None


def test_a_crashing_task_stops_the_extruder_and_faults_cleanly() -> None:
    """The supervisor: a task that dies (here the window handler, in the tuner's task)
    stops the feed, latches task_crashed and raises TaskCrashError."""
    from fcpd.daemon import TaskCrashError, WindowEvent

    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0}})

    async def broken_handler(ev: WindowEvent) -> None:
        if ev.record.index == 2:
            raise OSError("disk full")

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=10, seed=1,
                        on_window=broken_handler)
        with pytest.raises(TaskCrashError, match="fcpd-tuner crashed") as info:
            await daemon.run()
        assert isinstance(info.value.error, OSError)
        assert daemon.guard.fault is not None
        assert daemon.guard.fault.kind is FaultKind.TASK_CRASHED
        assert printer.command_mm3_s == 0.0
        assert asyncio.all_tasks() == {asyncio.current_task()}

    asyncio.run(main())


def test_a_tick_racing_a_crash_leaves_zero_in_force() -> None:
    """The supervisor latches task_crashed on the event loop, outside the tick lock, so a
    tick in the sensor's thread already past its guard check sends its command after the
    trip's stop. What follows the trip must fence it: the push loop's end takes the tick
    lock (that tick has finished by then) and the loop's last stop comes after, so zero
    is what stays in force, and no later tick commands anything."""
    import threading
    import time

    from fcpd.daemon import TaskCrashError
    from tests.realtime import REALTIME_GUARD

    cfg = FcpdConfig().with_overrides(
        {"window": {"duration_s": 1.0, "warmup_s": 0.2, "settle_s": 0.2},
         "guard": REALTIME_GUARD, "tuner": {"enabled": False}})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True)
    race = threading.Event()  # set by the crashing task: the next tick's send races it
    in_send = threading.Event()  # that tick is past its guard check
    raced: list[float] = []
    after: list[float] = []  # every command after the racing one
    daemon: Daemon | None = None

    class RacingFeed(FeedDrive):
        def send(self, q_mm3_s: float, t_s: float) -> None:
            ticking = threading.current_thread().name != "MainThread"
            if ticking and race.is_set() and not in_send.is_set():
                assert daemon is not None
                in_send.set()
                # Past its check, this tick sends after the trip and after the stop the
                # crash requests: the last tick there is, the case with no later tick's
                # zero to overwrite it.
                deadline = time.monotonic() + 2.0
                while not daemon.loop._stop.is_set() and time.monotonic() < deadline:
                    time.sleep(0.0005)
                time.sleep(0.02)  # the event loop goes on to end the push loop meanwhile
                raced.append(q_mm3_s)
            elif raced:
                after.append(q_mm3_s)
            printer.feed.send(q_mm3_s, t_s)

    async def main() -> None:
        nonlocal daemon
        daemon = Daemon(cfg, Hal(printer.sensor, RacingFeed(), printer.motion,
                                 printer.clock), virtual_time=False, max_windows=20, seed=1)

        async def boom() -> None:
            while printer.command_mm3_s <= 0.0:  # noqa: ASYNC110 - until it feeds
                await asyncio.sleep(0.01)
            race.set()
            while not in_send.is_set():  # noqa: ASYNC110 - a tick in the sensor's thread
                await asyncio.sleep(0)
            raise RuntimeError("status server died")

        daemon.add_task("boom", boom())
        with pytest.raises(TaskCrashError):
            await daemon.run()

    try:
        asyncio.run(main())
    finally:
        printer.close()
    assert daemon is not None and daemon.guard.fault is not None
    assert daemon.guard.fault.kind is FaultKind.TASK_CRASHED
    assert raced and raced[0] > 0.0  # the stale command was sent, after the stop request
    assert after and after[-1] == 0.0 and set(after) == {0.0}, after[:5]
    assert printer.command_mm3_s == 0.0


def test_a_rearm_is_refused_while_armed_and_while_a_cause_persists() -> None:
    # A re-arm while armed reset the PID mid-print (the feed fell to 0) and dropped the
    # open window; one after a frozen sensor, a stale PLC or a run of corrupt frames was
    # accepted, and the loop controlled blind until the detector tripped again.
    g, _ = _guard()
    _feed(g, 100)
    now = 100 * P
    assert g.rearm(now) == "already armed: nothing to re-arm"
    g.trip(FaultKind.SENSOR_FROZEN, now, "frozen")
    for seq in range(101, 161):  # still stuck at one value
        g.check_sample(seq * P, seq, 0.25)
    now = 160 * P
    assert "still repeats one value" in (g.rearm(now) or "")
    _feed(g, 5, start=161)  # changing again
    now = 165 * P
    assert "corrupt frames" in (g.rearm(now, bad_frames_in_row=20) or "")
    assert "no motion state from the PLC" in (g.rearm(now, motion_t_s=now - 0.5) or "")
    assert g.rearm(now, motion_t_s=now - 0.01, bad_frames_in_row=0) is None
    assert g.state is GuardState.ARMED


def test_a_tuner_task_failing_after_the_loop_ended_is_a_crash_that_keeps_its_windows() -> None:
    # After the window budget the daemon awaited the tuner task outside the supervisor: the
    # raw error escaped, no task_crashed was latched, and window 3, queued behind the
    # failing window 2, never reached the record or window handler.
    from fcpd.daemon import TaskCrashError, WindowEvent
    from fcpd.loop.window import WindowRecord

    cfg = FcpdConfig().with_overrides(
        {"window": {"duration_s": 1.0, "settle_s": 0.2, "warmup_s": 0.1}})
    stored: list[int] = []
    written: list[int] = []

    def on_record(rec: WindowRecord) -> None:
        stored.append(rec.index)

    async def on_window(ev: WindowEvent) -> None:
        if ev.record.index == 2:
            await asyncio.sleep(0.5)  # a slow disk; meanwhile the loop finishes window 3
            raise OSError("disk full")
        written.append(ev.record.index)

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1,
                        on_window=on_window, on_record=on_record)
        with pytest.raises(TaskCrashError, match="fcpd-tuner crashed"):
            await daemon.run()
        assert daemon.guard.fault is not None
        assert daemon.guard.fault.kind is FaultKind.TASK_CRASHED

    asyncio.run(main())
    assert stored == [1, 2, 3] and written == [1, 3]


def test_a_crash_lets_the_window_handler_under_way_finish() -> None:
    # The supervisor cancelled the tuner task inside the window handler, and the window
    # it was writing (already in the records) never reached the run folder.
    from fcpd.daemon import TaskCrashError, WindowEvent
    from fcpd.hal.types import MotionState

    cfg = FcpdConfig().with_overrides(
        {"window": {"duration_s": 2.0, "settle_s": 0.2, "warmup_s": 0.5}})
    written: list[int] = []

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)

        class CrashingMotion(MotionMonitor):
            def state(self) -> MotionState:
                if printer.clock.now_s() > 2.8:  # while window 1's handler still writes
                    raise OSError("PLC driver bug")
                return printer.motion.state()

        async def on_window(ev: WindowEvent) -> None:
            await asyncio.sleep(0.2)  # awaiting the store's commit, the run folder's write
            written.append(ev.record.index)

        hal = Hal(printer.sensor, printer.feed, CrashingMotion(), printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=5, seed=1,
                        on_window=on_window)
        with pytest.raises(TaskCrashError, match="fcpd-control crashed") as info:
            await daemon.run()
        result = info.value.result
        assert result is not None
        assert [r.index for r in result.records] == written and len(written) >= 2

    asyncio.run(main())


def test_a_tick_hung_while_holding_the_tick_lock_still_faults_on_time() -> None:
    # The watchdog skipped its check whenever a tick held the lock, so a tick hung for
    # 300 ms (a blocking call inside it) left its last command in force for 300 ms and the
    # fault came only after it (306 ms; with this fix 22 ms, deadline 20.5 ms).
    import threading
    import time

    from fcpd.hal.types import MotionState

    # A deadline of 100.5 ms, so a loaded CI host's stalls do not fault the loop before the
    # hang (20.5 ms did, once: no tick then reached the motion state, and nothing hung).
    cfg = FcpdConfig().with_overrides(
        {"window": {"warmup_s": 0.5},
         "guard": {"dropout_periods": 100, "overrun_burst_cycles": 2000}})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True)
    hang: dict[str, float] = {}

    class HangingMotion(MotionMonitor):
        def state(self) -> MotionState:
            if (threading.current_thread().name != "fcpd-guard" and "t" not in hang
                    and printer.plant.t_s > 0.6):
                hang["t"] = time.perf_counter()
                time.sleep(0.8)  # the hang under test, inside a tick
            return printer.motion.state()

    guard = Guard(cfg.guard, cfg.control.reference_n, printer.period_s)
    loop = ControlLoop(cfg.control, cfg.window, printer.sensor, printer.feed, HangingMotion(),
                       printer.clock, Gains(20, 40, 10, 0), wait_for_gains=False, guard=guard)
    faulted_s: list[float] = []
    kinds: list[str] = []

    def on_fault(fault: Fault) -> None:
        faulted_s.append(time.perf_counter())
        kinds.append(str(fault.kind))

    loop.fault_listeners.append(on_fault)
    watchdog = Watchdog(loop, printer.clock)

    async def main() -> None:
        watchdog.start()
        task = asyncio.create_task(loop.run())
        await asyncio.sleep(1.8)
        loop.request_stop()
        await task
        watchdog.stop()

    try:
        asyncio.run(main())
    finally:
        printer.close()
    assert "t" in hang and faulted_s, kinds
    # The deadline is 100.5 ms; the hang lasts 800. Slack for a loaded host.
    assert faulted_s[0] - hang["t"] < 0.4, (faulted_s[0] - hang["t"], kinds)


def test_a_constant_reading_bars_a_rearm_only_after_a_frozen_fault() -> None:
    # A sensor that reads exactly constant at rest, the extruder stopped by another fault,
    # must not be refused for good as "frozen".
    g, _ = _guard()
    _feed(g, 100)
    g.trip(FaultKind.SENSOR_DROPOUT, 100 * P, "dropout")
    for seq in range(101, 161):
        g.check_sample(seq * P, seq, 0.0)  # at rest, quantised to one value
    assert g.rearm(160 * P) is None


def test_a_restart_after_a_frozen_fault_is_refused_while_the_sensor_stays_frozen() -> None:
    # After a restart the frozen fault is inside the restart interlock's; the re-arm was
    # granted on a still frozen sensor, and the loop controlled on a stale value.
    from fcpd.interlock import InterlockState, restored_fault

    frozen = Fault(FaultKind.SENSOR_FROZEN, "the force sensor repeats itself", 5.0, {})
    previous = InterlockState(4242, "2026-12-20T10:00:00+00:00", False, frozen.as_dict())
    once = restored_fault(previous, None, 0.0)
    assert once is not None
    twice = restored_fault(InterlockState(4243, "t", False, once.as_dict()), None, 0.0)
    assert twice is not None and twice.details["restarts_n"] == 2
    for fault in (once, twice):
        g, _ = _guard(frozen_samples=50)
        g.restore(fault)
        for seq in range(1, 61):
            g.check_sample(seq * P, seq, 0.2)  # the same value, 60 times
        why = g.rearm(60 * P)
        assert why is not None and "still repeats one value" in why
        _feed(g, 60, start=61)  # it reads again
        assert g.rearm(120 * P) is None
    # A restart after another fault is not barred by a constant reading at rest.
    dropout = Fault(FaultKind.SENSOR_DROPOUT, "no sample", 5.0, {})
    other = restored_fault(InterlockState(1, "t", False, dropout.as_dict()), None, 0.0)
    assert other is not None
    g, _ = _guard(frozen_samples=50)
    g.restore(other)
    for seq in range(1, 61):
        g.check_sample(seq * P, seq, 0.0)
    assert g.rearm(60 * P) is None


def test_the_feed_is_armed_under_the_tick_lock_in_a_rearm() -> None:
    # The drive was armed after the re-arm let the tick lock go; the watchdog, taking the
    # lock in between, saw an armed guard over a self-disarmed drive and latched link_lost
    # just after a re-arm that had reported success (2 in 30 over the emulated links).
    cfg = FcpdConfig()
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    held: list[bool] = []

    class Feed(FeedDrive):
        def send(self, q_mm3_s: float, t_s: float) -> None:
            printer.feed.send(q_mm3_s, t_s)

        def arm(self) -> None:
            held.append(loop.tick_lock.locked())

    guard = Guard(cfg.guard, cfg.control.reference_n, printer.period_s)
    loop = ControlLoop(cfg.control, cfg.window, printer.sensor, Feed(), printer.motion,
                       printer.clock, Gains(20, 40, 10, 0), wait_for_gains=False, guard=guard)
    for seq in range(1, 50):
        guard.check_sample(seq * printer.period_s, seq, 0.3 + 1e-4 * (seq % 7))
    guard.trip(FaultKind.LINK_LOST, 49 * printer.period_s, "link lost")
    assert loop.rearm() is None
    assert held == [True]


def test_a_crash_after_the_relay_still_reports_it() -> None:
    from fcpd.daemon import TaskCrashError

    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0, "settle_s": 0.2},
                                       "tuner": {"initial": "relay", "relay": {"skip_s": 0.5}}})

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        daemon = Daemon(cfg, Hal(printer.sensor, printer.feed, printer.motion, printer.clock),
                        virtual_time=True, max_windows=6, seed=1)

        async def boom() -> None:
            while daemon.loop.stats.windows_n < 3:  # noqa: ASYNC110 - polling the loop
                await asyncio.sleep(0)
            raise RuntimeError("status server died")

        daemon.add_task("boom", boom())
        with pytest.raises(TaskCrashError) as info:
            await daemon.run()
        result = info.value.result
        assert result is not None and result.records[0].relay
        assert result.relay is not None  # the summary's relay line

    asyncio.run(main())


def test_a_rearm_does_not_wait_for_a_hung_tick() -> None:
    # It took the tick lock unconditionally, so behind a hung tick (in the sensor's thread)
    # it blocked the event loop it runs on.
    import threading

    cfg = FcpdConfig()
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    guard = Guard(cfg.guard, cfg.control.reference_n, printer.period_s)
    loop = ControlLoop(cfg.control, cfg.window, printer.sensor, printer.feed, printer.motion,
                       printer.clock, Gains(20, 40, 10, 0), wait_for_gains=False, guard=guard)
    guard.trip(FaultKind.SENSOR_DROPOUT, 0.0, "dropout")
    held = threading.Event()
    release = threading.Event()

    def hung_tick() -> None:
        with loop.tick_lock:
            held.set()
            release.wait(5.0)

    thread = threading.Thread(target=hung_tick)
    thread.start()
    try:
        held.wait(1.0)
        assert loop.rearm() == "a control tick is still running (hung?): not re-armed"
    finally:
        release.set()
        thread.join()


def test_silence_with_the_sensor_link_down_is_a_lost_link_not_a_dropout() -> None:
    g, faults = _guard()
    _feed(g, 100)
    g.poll(100 * P + 0.01, links_down=("sensor",))
    assert [f.kind for f in faults] == [FaultKind.LINK_LOST]
    g2, faults2 = _guard()
    _feed(g2, 100)
    g2.poll(100 * P + 0.01)
    assert [f.kind for f in faults2] == [FaultKind.SENSOR_DROPOUT]


def test_an_abort_on_a_superseded_peak_records_the_peak_and_steps_on_the_ticks_force() -> None:
    # The recovery step after a soft-limit abort stepped the PID on the peak that tripped
    # the guard, a force no tick measured.
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0, "warmup_s": 1.0},
                                       "guard": {"soft_limit_factor": 2.0}})  # soft 0.6 N
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    inner = printer.sensor
    spiked: list[ForceSample] = []
    steps_before: list[int] = []
    stepped: list[float] = []

    class PeakSensor(ForceSensor):
        @property
        def period_s(self) -> float:
            return inner.period_s

        async def read(self) -> ForceSample:
            sample = await inner.read()
            if not spiked and sample.t_s >= 1.5:  # inside window 1
                for _ in range(3):  # with this one, 4 superseded: 5 periods pass
                    sample = await inner.read()
                sample = dataclasses.replace(await inner.read(), peak_n=0.7)
                spiked.append(sample)
                steps_before.append(len(stepped))  # the next step is this tick's
            return sample

    guard = Guard(cfg.guard, cfg.control.reference_n, printer.period_s)
    loop = ControlLoop(cfg.control, cfg.window, PeakSensor(), TapFeed(printer),
                       printer.motion, printer.clock, Gains(10, 20, 0, 0),
                       wait_for_gains=False, guard=guard, max_windows=1)
    step_periods: list[int] = []
    step = loop.pid.step

    def recording_step(ref_n: float, force_n: float, periods: int = 1) -> float:
        stepped.append(force_n)
        step_periods.append(periods)
        return step(ref_n, force_n, periods)

    loop.pid.step = recording_step  # type: ignore[method-assign,assignment]
    asyncio.run(loop.run())
    rec = loop.windows.get_nowait()
    assert rec is not None and rec.status == "aborted"
    assert rec.extra["abort_reason"] == "soft_force_limit"
    assert rec.extra["abort_force_n"] == 0.7
    (sample,) = spiked
    (i,) = steps_before
    assert 0.7 not in stepped and stepped[i] == sample.force_n
    # ... over the periods that passed, as every tick steps (it stepped one).
    assert step_periods[i] == 5


@pytest.mark.parametrize("step", [1, 3, 5, 9])
def test_the_hard_limit_s_look_ahead_reads_a_ramp_alike_across_sample_gaps(step: int) -> None:
    # The slope filter took one period per sample: with samples 9 periods apart (a link
    # that batches them, below the overrun fault's 10) a 5 N/s ramp read as 45 N/s and
    # latched hard_force_limit at 2.06 N instead of about 2.45 N.
    guard = Guard(GuardConfig(), 0.3, 1e-3)
    seq = 0
    while guard.fault is None and seq < 100_000:
        seq += step
        guard.check_sample(seq * 1e-3, seq, 0.3 + 5.0 * seq * 1e-3)
    assert guard.fault is not None and guard.fault.kind is FaultKind.HARD_FORCE_LIMIT
    assert guard.slope_n_s == pytest.approx(5.0, rel=0.02)
    assert 2.44 <= 0.3 + 5.0 * seq * 1e-3 <= 2.5


def test_a_new_controller_starts_with_a_clean_oscillation_detector() -> None:
    # The variance carried across the gain swap: a predecessor's oscillation, just under
    # the limit, was charged to the next controller in its first milliseconds.
    g, _ = _guard(oscillation_rms_factor=1.0, oscillation_window_s=0.25)
    _feed(g, 500)
    amplitude = 0.95 * math.sqrt(2) * REF  # just under the limit: no abort
    for s in range(501, 1500):
        assert g.check_sample(s * P, s, REF + amplitude * math.sin(2 * math.pi * 30 * s * P)) \
            is None
    assert g.oscillation_rms_n > 0.8 * REF
    g.new_controller()
    assert g.oscillation_rms_n == 0.0
    # In the daemon's loop: every window that opens on new gains calls it.
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 1.0, "settle_s": 0.2,
                                                  "warmup_s": 0.5}})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    guard = Guard(cfg.guard, cfg.control.reference_n, printer.period_s)
    opened: list[int] = []
    guard.new_controller = lambda: opened.append(1)  # type: ignore[method-assign]
    loop = ControlLoop(cfg.control, cfg.window, printer.sensor, printer.feed, printer.motion,
                       printer.clock, Gains(10, 20, 10, 10), wait_for_gains=True,
                       guard=guard, max_windows=3)
    records = asyncio.run(run_with_tuner(loop))
    assert len(records) == 3 and len(opened) == 3


def test_a_hard_limit_within_the_dead_time_is_excused_once_per_gains_not_at_every_rearm(
) -> None:
    # The excuse (the window partial, its gains run again once re-armed) came at every
    # re-arm, so gains that tripped the hard limit 3 samples into each of their windows
    # were never charged (a review of the fix, 2026-12-21). Their retry's fault is theirs.
    g0, g1 = Gains(10, 20, 10, 10), Gains(80, 5, 0, 0)

    class Spiky(ForceSensor):
        def __init__(self, inner: ForceSensor) -> None:
            self.inner = inner
            self.loop_: ControlLoop | None = None

        @property
        def period_s(self) -> float:
            return self.inner.period_s

        async def read(self) -> ForceSample:
            s = await self.inner.read()
            lp = self.loop_
            if (lp is not None and lp._acc is not None and lp._acc.gains == g1
                    and s.seq - lp._open_seq == 3):
                return dataclasses.replace(s, peak_n=3.0)  # above the 2.5 N hard limit
            return s

    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 1.0, "settle_s": 0.2,
                                                  "warmup_s": 0.2}})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    sensor = Spiky(printer.sensor)
    guard = Guard(cfg.guard, cfg.control.reference_n, printer.period_s)
    loop = ControlLoop(cfg.control, cfg.window, sensor, printer.feed, printer.motion,
                       printer.clock, g0, wait_for_gains=False, guard=guard)
    sensor.loop_ = loop
    watchdog = Watchdog(loop, printer.clock)
    faults: list[Fault] = []
    loop.fault_listeners.append(faults.append)

    async def main() -> list[Any]:
        recs: list[Any] = []
        watchdog.start()
        task = asyncio.create_task(loop.run())
        loop.propose(g1)
        rearms = 0
        while rearms < 4 and printer.clock.now_s() < 20:
            await asyncio.sleep(0)
            while not loop.windows.empty():
                recs.append(loop.windows.get_nowait())
            if (guard.fault is not None and printer.clock.now_s() > faults[-1].t_s + 0.1
                    and loop.rearm() is None):
                rearms += 1
        loop.request_stop()
        await task
        watchdog.stop()
        while not loop.windows.empty():
            recs.append(loop.windows.get_nowait())
        return [r for r in recs if r is not None]

    recs = asyncio.run(main())
    g1_recs = [(r.status, bool(r.extra.get("retried"))) for r in recs if r.gains == g1]
    assert g1_recs == [("partial", True), ("aborted", False)]
    assert [str(f.kind) for f in faults] == ["hard_force_limit"] * 2
    assert loop.stats.aborted_windows_n == 1 and loop.stats.retried_windows_n == 1
