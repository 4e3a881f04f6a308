"""The control task on a virtual clock: rate, windows, missed cycles, swaps and stops."""

from __future__ import annotations

import asyncio
import itertools

import pytest

from fcpd.config import ControlConfig, FcpdConfig, WindowConfig
from fcpd.hal.clock import VirtualClock
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.loop.control import ControlLoop
from fcpd.loop.gains import Gains
from fcpd.loop.window import WindowRecord
from tests.fakes import ClockedFeed, RecordingFeed, ScriptedSensor, StillMotion

PERIOD_S = 1e-3
G0 = Gains(kp=5.0, ki=10.0, kd=0.0, kdd=0.0)
WINDOW = WindowConfig(duration_s=1.0, settle_s=0.1, warmup_s=0.2)


def make_loop(
    sensor: ScriptedSensor, feed: RecordingFeed, *, wait: bool, max_windows: int | None = None
) -> ControlLoop:
    return ControlLoop(
        ControlConfig(reference_n=0.3), WINDOW, sensor, feed, StillMotion(), sensor.clock, G0,
        wait_for_gains=wait, max_windows=max_windows,
    )


async def run_with_tuner(loop: ControlLoop, propose: bool = True) -> list[WindowRecord]:
    """Run the loop with a stand-in tuner that proposes new gains after every window."""
    records: list[WindowRecord] = []

    async def tuner() -> None:
        while (rec := await loop.windows.get()) is not None:
            records.append(rec)
            if propose:
                loop.propose(Gains(kp=rec.gains.kp + 1, ki=10.0, kd=0.0, kdd=0.0))

    task = asyncio.create_task(tuner())
    await loop.run()
    loop.windows.put_nowait(None)
    await task
    assert asyncio.all_tasks() == {asyncio.current_task()}, "the loop left tasks behind"
    return records


def test_loop_ticks_once_per_sample_at_the_sensor_rate() -> None:
    clock = VirtualClock()
    sensor = ScriptedSensor(clock, PERIOD_S, lambda t: 0.25, n_samples=3500)
    feed = RecordingFeed()
    loop = make_loop(sensor, feed, wait=True)
    records = asyncio.run(run_with_tuner(loop))

    assert loop.stats.ticks_n == 3500
    assert loop.stats.missed_cycles_n == 0
    ok = [r for r in records if r.status == "ok"]
    assert [r.index for r in ok] == [1, 2, 3]
    for r in ok:
        assert r.t_end_s - r.t_start_s == pytest.approx(1.0)
        assert r.samples_n == 900  # 1 s minus 0.1 s settle, at 1 kHz
    # Windows follow each other without a gap when the loop waits for the tuner.
    assert ok[1].t_start_s == pytest.approx(ok[0].t_end_s)
    assert ok[0].t_start_s == pytest.approx(0.2 + PERIOD_S, abs=PERIOD_S)
    assert [r.gains.kp for r in ok] == [5.0, 6.0, 7.0]
    assert records[-1].status == "partial"


def test_one_command_per_period_on_the_simulated_printers_clock() -> None:
    """The clock the commands are stamped with is the printer's virtual clock, read at
    send time: one command per 1 ms period, none skipped, none doubled."""
    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 1.0, "settle_s": 0.1,
                                                  "warmup_s": 0.1}})
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    assert isinstance(printer.clock, VirtualClock)
    feed = ClockedFeed(printer.clock, printer.feed)
    loop = ControlLoop(cfg.control, cfg.window, printer.sensor, feed, printer.motion,
                       printer.clock, G0, wait_for_gains=True, max_windows=3)
    asyncio.run(run_with_tuner(loop))
    times = feed.times_s[:-1]  # the last command is the stop
    assert len(times) == loop.stats.ticks_n == 3100  # 0.1 s warm-up + 3 windows of 1 s
    assert {round(b - a, 9) for a, b in itertools.pairwise(times)} == {PERIOD_S}
    assert printer.plant.t_s == pytest.approx(times[-1])


def test_rmse_is_that_of_the_scored_samples() -> None:
    clock = VirtualClock()
    # Force alternates ±0.05 N around the 0.3 N reference: RMSE exactly 0.05 N.
    sensor = ScriptedSensor(clock, PERIOD_S, lambda t: 0.3 + (0.05 if round(t * 1000) % 2
                                                              else -0.05), n_samples=1300)
    loop = make_loop(sensor, RecordingFeed(), wait=True, max_windows=1)
    (rec,) = asyncio.run(run_with_tuner(loop))
    assert rec.rmse_n == pytest.approx(0.05)
    assert rec.max_abs_error_n == pytest.approx(0.05)
    assert rec.mean_error_n == pytest.approx(0.0, abs=1e-3)


def test_missed_cycles_are_counted_and_skipped_not_replayed() -> None:
    clock = VirtualClock()
    sensor = ScriptedSensor(clock, PERIOD_S, lambda t: 0.3, n_samples=2000,
                            skip=lambda seq: seq % 100 == 0)
    feed = RecordingFeed()
    loop = make_loop(sensor, feed, wait=True)
    asyncio.run(run_with_tuner(loop))
    # Seq 100, 200, ... 2000 are dropped; the drop of the very last one is never seen.
    assert loop.stats.missed_cycles_n == 19
    assert loop.stats.ticks_n == 1980
    assert len(feed.commands) == 1980 + 1  # one command per sample received, plus the stop


def test_loop_keeps_the_last_controller_while_the_tuner_is_silent() -> None:
    clock = VirtualClock()
    sensor = ScriptedSensor(clock, PERIOD_S, lambda t: 0.25, n_samples=3000)
    feed = RecordingFeed()
    loop = make_loop(sensor, feed, wait=False)
    records = asyncio.run(run_with_tuner(loop, propose=False))
    # One window, then the loop goes on controlling with G0 without opening another.
    assert [r.status for r in records] == ["ok"]
    assert loop.gains == G0
    assert len(feed.commands) == 3001
    # Feeding all along once the start ramp has brought the reference above the 0.25 N
    # measured (at 0.25/0.3 of the 1 s ramp); zero only at the very end (the stop).
    ramp_s = ControlConfig().start_ramp_s
    assert all(u > 0 for t, u in feed.commands[:-1] if t > ramp_s)
    assert feed.commands[-1][1] == 0.0


def test_a_proposal_that_arrives_while_a_window_is_open_waits_for_it_to_end() -> None:
    # The loop opens windows of its own (the first, the retry after a re-arm); a proposal
    # landing in one of them (a fit started before a fault, finished after the re-arm)
    # replaced the open window, which vanished without a record.
    late = Gains(kp=7.0, ki=10.0, kd=0.0, kdd=0.0)
    loops: list[ControlLoop] = []

    def force_n(t_s: float) -> float:
        if round(t_s * 1e3) == 500:  # window 1 runs from 0.2 s to 1.2 s
            loops[0].propose(late)
        return 0.25

    clock = VirtualClock()
    sensor = ScriptedSensor(clock, PERIOD_S, force_n, n_samples=2600)
    loops.append(make_loop(sensor, RecordingFeed(), wait=False))
    records = asyncio.run(run_with_tuner(loops[0], propose=False))
    first, second = records[0], records[1]
    assert (first.index, first.gains, first.status) == (1, G0, "ok")
    assert first.t_end_s - first.t_start_s == pytest.approx(1.0)
    assert (second.index, second.gains) == (2, late)
    assert second.t_start_s == pytest.approx(first.t_end_s, abs=2 * PERIOD_S)


def test_request_stop_ends_with_zero_feed_and_keeps_the_partial_window() -> None:
    clock = VirtualClock()
    sensor = ScriptedSensor(clock, PERIOD_S, lambda t: 0.25, n_samples=100_000)
    feed = RecordingFeed()
    loop = make_loop(sensor, feed, wait=True)

    async def main() -> list[WindowRecord]:
        async def stopper() -> None:
            # Polls virtual time, which the sensor advances between its periodic yields.
            while clock.now_s() < 1.7:  # noqa: ASYNC110
                await asyncio.sleep(0)
            loop.request_stop()

        stop_task = asyncio.create_task(stopper())
        records = await run_with_tuner(loop)
        await stop_task
        return records

    records = asyncio.run(main())
    assert feed.commands[-1][1] == 0.0
    assert clock.now_s() < 2.5
    assert records[-1].status == "partial"
