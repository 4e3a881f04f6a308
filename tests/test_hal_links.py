"""fcpd over real links: the daemon, open_link_hal and the emulated printer (sensor and
stepper over loopback TCP, the fake PLC over ADS), all in this process on 127.0.0.1."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from fcpd.config import FcpdConfig
from fcpd.daemon import Daemon
from fcpd.drivers.config import SensorLinkConfig
from fcpd.drivers.link import LinkState
from fcpd.drivers.messages import AgentState
from fcpd.drivers.sensor import LinkForceSensor, SensorLinkDownError
from fcpd.emulate.cli import emulated_config
from fcpd.emulate.printer import EmulatedPrinter, start_emulated_printer
from fcpd.hal.clock import MonotonicClock
from fcpd.hal.types import ForceSample
from fcpd.hal_links import LinkHal, LinkOpenError, TolerantSensor, open_link_hal
from fcpd.loop.guard import FaultKind, GuardState
from tests.linkkit import closed_port, run, wait_for

# Short windows so a test sees several in a few seconds.
SHORT_WINDOWS: dict[str, dict[str, Any]] = {
    "window": {"duration_s": 1.0, "settle_s": 0.1, "warmup_s": 0.2},
    "control": {"rate_hz": 500.0, "start_ramp_s": 0.2},
}
# The guard's timing limits are loosened for a loaded 2-core CI machine, where the
# emulator's plant thread, the daemon's loop and the tuner's worker share the cores with
# other jobs: a scheduling stall of 20-50 ms would otherwise trip a dropout or an overrun
# burst and end a test that is about the links, not the scheduler. The force limits stay.
LOOSE_GUARD = {"dropout_periods": 50, "overrun_burst_cycles": 100, "frozen_samples": 0,
               "motion_timeout_s": 1.0}
# Quick reconnects; a dead-man long enough for stalls. 50 ms, the agent's default cap,
# was not: the tuning test's agent tripped it in 1 of 9 runs on an idle 2-core VM and in
# most under two busy processes (2026-12-20, with the code of the morning as with today's),
# so the emulator's agent is started allowing 200 ms (_config).
SENSOR_LINK = {"backoff_initial_s": 0.05, "backoff_max_s": 0.2, "idle_timeout_s": 0.5}
STEPPER_LINK = {"deadman_ms": 200, "backoff_initial_s": 0.05, "backoff_max_s": 0.2}
PLC_LINK = {"reconnect_initial_s": 0.05, "reconnect_max_s": 0.2}


# Gentle first gains: the paper's hand tuning (Kp = Ki = 50) peaks at 1.04-1.21 N on this
# plant over the links (seen 2026-12-20, over ptys and over TCP, where it aborted window 1
# of the tuning test in 4 runs of 6 on an idle 2-core VM), at the soft limit (1.05 N), and
# these tests are about the links, not the gains.
GENTLE_GAINS = {"kp": 20.0, "ki": 20.0, "kd": 0.0, "kdd": 0.0}


def _config(guard: dict[str, Any] | None = None, tuner: bool = True) -> FcpdConfig:
    base = emulated_config()
    links = base.links.model_dump()
    links["stepper"]["deadman_ms"] = STEPPER_LINK["deadman_ms"]  # the emulator's cap
    return base.with_overrides({
        **SHORT_WINDOWS, "guard": guard if guard is not None else LOOSE_GUARD,
        # The manual start, not the relay configs/emulated.toml names: a relay needs a
        # window longer than these tests' 1 s ones.
        "tuner": {"enabled": tuner, "initial": "manual", "manual_gains": GENTLE_GAINS},
        "links": links,
    })


def _link_config(cfg: FcpdConfig, printer: EmulatedPrinter) -> FcpdConfig:
    real = printer.links_config(cfg, **SENSOR_LINK)
    links = real.links.model_dump()
    links["stepper"].update(STEPPER_LINK)
    links["plc"].update(PLC_LINK)
    return real.with_overrides({"links": links})


async def _open(guard: dict[str, Any] | None = None, tuner: bool = True
                ) -> tuple[FcpdConfig, EmulatedPrinter, LinkHal]:
    cfg = _config(guard, tuner)
    printer = await start_emulated_printer(cfg, any_port=True)
    cfg = _link_config(cfg, printer)
    try:
        links = await open_link_hal(cfg, MonotonicClock(), ready_timeout_s=5.0)
    except BaseException:
        await printer.close()
        raise
    return cfg, printer, links


def test_daemon_over_real_links_completes_windows_and_tunes() -> None:
    async def main() -> None:
        cfg, printer, links = await _open()
        try:
            daemon = Daemon(cfg, links.hal, virtual_time=False, max_windows=3, seed=1,
                            stop_on_fault=True)
            result = await daemon.run()
            status = daemon.snapshot()
        finally:
            await links.close()
            await printer.close()
        ok = [r for r in result.records if r.scored]
        # No fault at all. (Until 2026-12-20 every run latched a sensor_dropout about
        # 0.1 s after its last window: the ticks had ended in the sensor's thread while the
        # event loop ran the tuner's last refit, and the guard stayed armed till then.)
        assert not result.faults, result.faults
        # Three windows, each ended by its time or by the guard judging its gains: window
        # 3's design point (Kp 49, Ki 24) reaches the soft limit now and then when two busy
        # processes share the cores (1 run in 6, 2026-12-20), which is the guard at work.
        assert len(result.records) == 3, [(r.index, r.status) for r in result.records]
        ends = [(r.status, r.extra.get("abort_reason")) for r in result.records]
        assert all(status == "ok" or why in ("soft_force_limit", "oscillation")
                   for status, why in ends), ends
        assert len(ok) >= 2 and all(r.status == "ok" for r in ok)
        # The tuner proposed a different controller for each window.
        assert len({r.gains for r in result.records}) == 3
        # The loop held the force near the reference over the links. A loop that did not
        # act, or acted on garbage, would sit at 0 N (RMSE = F_r) or run away (aborted).
        # Only loosely: windows 2 and 3 run design points, and every window's RMSE depends
        # on the host's timing (0.20 N = 0.67 F_r for window 3 on a loaded CI host,
        # 2026-12-20, where 0.2 N was the bound; 0.14 / 0.12 / 0.22 N with four busy
        # processes on this VM's two cores, 0.08-0.13 N idle).
        f_r = cfg.control.reference_n
        rmse = [r.rmse_n for r in ok]
        assert all(x < 0.9 * f_r for x in rmse) and min(rmse) < 0.6 * f_r, (rmse, f_r)
        assert max(r.force_max_n for r in ok) < cfg.guard.hard_limit_n
        # The plant really was fed through the agent, and the PLC reported the tower. (About
        # one FEED a control tick: 1,562 arrived with two benchmark jobs running, 912 with
        # the whole suite as well, on this VM's two cores, 2026-12-21, the rest missed
        # cycles: the bound says fed, not fast.)
        assert printer.emulator.agent.counters.feeds_n > 500
        assert any(r.head_speed_mean_mm_s > 1.0 for r in ok)
        links_st = status["links"]
        assert links_st["sensor"]["up"] and links_st["sensor"]["bad_frames"] == 0
        assert links_st["feed"]["acks"] > 100 and links_st["motion"]["state"] == "connected"
        print(f"\nreal links: RMSE {[round(r.rmse_n, 4) for r in ok]} N, missed cycles"
              f" {result.stats.missed_cycles_n}, ack RTT max"
              f" {links_st['feed']['ack_rtt_max_ms']:.2f} ms")

    run(main(), timeout_s=40.0)


@contextlib.asynccontextmanager
async def _service_on_links() -> AsyncIterator[tuple[Daemon, EmulatedPrinter, LinkHal]]:
    """A daemon as the service runs it (no window budget, faults wait for a re-arm) over
    the emulated links, controlling (200 ticks) when this yields; stopped and closed after."""
    cfg, printer, links = await _open(tuner=False)
    daemon = Daemon(cfg, links.hal, virtual_time=False, max_windows=None, seed=1,
                    stop_on_fault=False)
    task = asyncio.create_task(daemon.run())
    try:
        await wait_for(lambda: daemon.loop.stats.ticks_n > 200, 5.0, "ticks")
        yield daemon, printer, links
    finally:
        daemon.request_stop()
        await task
        await links.close()
        await printer.close()


def test_sensor_loss_faults_reconnects_and_waits_for_rearm() -> None:
    async def main() -> None:
        async with _service_on_links() as (daemon, printer, links):
            emu = printer.emulator
            assert links.feed.armed and daemon.guard.armed
            # Unplug the sensor: its server goes away, the port refuses connections.
            await emu.sensor_endpoint.close()
            t_fault = await wait_for(lambda: daemon.guard.fault is not None, 1.0, "fault")
            fault = daemon.guard.fault
            assert fault is not None
            assert fault.kind in (FaultKind.LINK_LOST, FaultKind.SENSOR_DROPOUT)
            await wait_for(lambda: not links.feed.armed, 1.0, "stepper disarmed")
            await wait_for(lambda: emu.plant.q_cmd_mm3_s == 0.0, 1.0, "feed stopped")
            await asyncio.sleep(0.3)  # stays down for a while
            # Plug it back in: the link returns within 2 s ...
            await emu.sensor_endpoint.start()
            t_back = await wait_for(lambda: links.sensor.link_up, 2.0, "reconnect")
            await wait_for(lambda: links.sensor.stats.samples_n > 0
                           and daemon.guard.last_arrival_s is not None
                           and time.perf_counter() - daemon.guard.last_arrival_s < 0.05,
                           2.0, "samples again")
            # ... but nothing re-arms by itself.
            await asyncio.sleep(0.3)
            assert daemon.guard.state is GuardState.FAULTED
            assert not links.feed.armed
            assert emu.plant.q_cmd_mm3_s == 0.0
            assert emu.agent.state is not AgentState.RUNNING
            assert printer.fault_flag() is True  # the PLC was told to pause
            # The explicit re-arm brings control back.
            assert daemon.rearm() is None
            assert links.feed.armed
            ticks = daemon.loop.stats.ticks_n
            await wait_for(lambda: emu.plant.q_cmd_mm3_s > 0.0, 2.0, "feeding again")
            assert daemon.loop.stats.ticks_n > ticks
            await wait_for(lambda: printer.fault_flag() is False, 1.0, "flag cleared")
            outage = links.links_status()["sensor"]
            assert outage["reconnects"] >= 1
            print(f"\nsensor loss: fault after {1e3 * t_fault:.1f} ms ({fault.kind}),"
                  f" reconnect {1e3 * t_back:.0f} ms after the server returned")

    run(main(), timeout_s=30.0)


def test_a_stepper_link_reset_faults_and_an_explicit_rearm_recovers() -> None:
    # The drive disarmed itself on the reset, and its link_up stayed False until an arm
    # that only a successful re-arm makes: every re-arm was refused ("link down: feed").
    from fcpd.drivers.endpoint import TcpServerEndpoint

    async def main() -> None:
        async with _service_on_links() as (daemon, printer, links):
            emu = printer.emulator
            endpoint = emu.stepper_endpoint
            assert isinstance(endpoint, TcpServerEndpoint)
            endpoint.drop_peer(reset=True)
            await wait_for(lambda: daemon.guard.fault is not None, 1.0, "fault")
            await wait_for(lambda: links.feed.link.connected and links.feed.agent_answering,
                           3.0, "the stepper link back")
            assert not links.feed.armed and daemon.guard.state is GuardState.FAULTED
            assert daemon.rearm() is None
            assert links.feed.armed
            await wait_for(lambda: emu.plant.q_cmd_mm3_s > 0.0, 2.0, "feeding again")

    run(main(), timeout_s=30.0)


@pytest.mark.parametrize("how", ["silent", "reset"])
def test_plc_loss_faults_within_200_ms(how: str) -> None:
    async def main() -> None:
        # The guard's motion timeout at its default (0.2 s); only the sensor timing limits
        # stay loose. The ADS link's own heartbeat (40 ms x 3) is what notices first.
        guard = {**LOOSE_GUARD, "motion_timeout_s": 0.2}
        cfg, printer, links = await _open(guard, tuner=False)
        daemon = Daemon(cfg, links.hal, virtual_time=False, max_windows=None, seed=1,
                        stop_on_fault=False)
        task = asyncio.create_task(daemon.run())
        plc = printer.plc
        assert plc is not None
        try:
            await wait_for(lambda: daemon.loop.stats.ticks_n > 200, 5.0, "ticks")
            assert daemon.guard.state is GuardState.ARMED
            t0 = time.perf_counter()
            if how == "silent":
                plc.silent = True  # answers nothing, sends nothing (a hung PLC or cable)
            else:
                await plc.stop()  # the PLC goes away: connections reset, port closed
            await wait_for(lambda: daemon.guard.fault is not None, 1.0, "fault")
            detect_s = time.perf_counter() - t0
            fault = daemon.guard.fault
            assert fault is not None
            assert fault.kind in (FaultKind.LINK_LOST, FaultKind.PLC_LOST)
            await wait_for(lambda: not links.feed.armed, 1.0, "stepper disarmed")
            print(f"\nPLC {how}: fault after {1e3 * detect_s:.0f} ms ({fault.kind})")
            assert detect_s <= 0.2
        finally:
            daemon.request_stop()
            await task
            await links.close()
            await printer.close()

    run(main(), timeout_s=30.0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.mark.parametrize("dead", ["sensor", "stepper", "plc"])
def test_open_link_hal_names_the_link_that_does_not_answer(dead: str) -> None:
    async def main() -> None:
        cfg = _config()
        printer = await start_emulated_printer(cfg, any_port=True)
        try:
            cfg = _link_config(cfg, printer)
            links = cfg.links.model_dump()
            port = _free_port()  # nothing listens there
            if dead == "plc":
                links["plc"]["tcp_port"] = port
                where = f"127.0.0.1:{port}"
            else:
                links[dead]["url"] = where = f"tcp://127.0.0.1:{port}"
            cfg = cfg.with_overrides({"links": links})
            with pytest.raises(LinkOpenError) as err:
                await open_link_hal(cfg, MonotonicClock(), ready_timeout_s=0.5)
            text = str(err.value)
            assert where in text and "not ready after 0.5 s" in text
            name = {"sensor": "force sensor link", "stepper": "stepper link",
                    "plc": "PLC link"}[dead]
            assert text.startswith(name), text
            assert "check" in text
            # What was opened was closed again: the emulator sees no client left.
            await asyncio.sleep(0.1)
            if dead != "sensor":
                assert not printer.emulator.sensor_endpoint.has_peer  # type: ignore[attr-defined]
        finally:
            await printer.close()

    run(main(), timeout_s=15.0)


def test_open_link_hal_waits_for_an_average_tare_longer_than_its_timeout() -> None:
    # 400 tare samples at 500 Hz take 0.8 s, more than the 0.5 s ready timeout: that start
    # always failed, and the hint said no sample arrived.
    async def main() -> None:
        cfg = _config()
        printer = await start_emulated_printer(cfg, any_port=True)
        try:
            cfg = _link_config(cfg, printer)
            links = cfg.links.model_dump()
            assert links["sensor"]["rate_hz"] == 500.0
            links["sensor"]["tare"] = {"mode": "average", "samples_n": 400}
            cfg = cfg.with_overrides({"links": links})
            opened = await open_link_hal(cfg, MonotonicClock(), ready_timeout_s=0.5)
            sensor = opened.sensor
            assert sensor.taring_n is None and sensor.tare_n != 0.0
            await opened.close()
        finally:
            await printer.close()

    run(main(), timeout_s=15.0)


def test_open_link_hal_names_a_motion_symbol_the_plc_does_not_serve() -> None:
    # A mistyped symbol passed start-up: the field read as its default (printing false)
    # while the PLC printed. Its state is never fresh now, and the error names it.
    async def main() -> None:
        cfg = _config()
        printer = await start_emulated_printer(cfg, any_port=True)
        try:
            cfg = _link_config(cfg, printer)
            links = cfg.links.model_dump()
            links["plc"]["motion"]["struct_symbol"] = "GVL_Fcpd.stMotio"
            cfg = cfg.with_overrides({"links": links})
            with pytest.raises(LinkOpenError) as err:
                await open_link_hal(cfg, MonotonicClock(), ready_timeout_s=0.5)
            assert "the PLC does not serve GVL_Fcpd.stMotio (symbol 'GVL_Fcpd.stMotio' not" \
                " found" in str(err.value), str(err.value)
        finally:
            await printer.close()

    run(main(), timeout_s=15.0)


def test_open_link_hal_refuses_a_config_without_links() -> None:
    async def main() -> None:
        cfg = _config().with_overrides({"links": {"sensor": None}})
        with pytest.raises(LinkOpenError, match=r"\[links.sensor\] is not configured"):
            await open_link_hal(cfg, MonotonicClock())
        bad = _config().model_dump()
        bad["links"]["sensor"]["rate_hz"] = 1000.0
        with pytest.raises(LinkOpenError, match="differs from"):
            await open_link_hal(FcpdConfig.model_validate(bad), MonotonicClock())

    run(main(), timeout_s=5.0)


def test_tolerant_sensor_yields_to_the_event_loop_once_the_link_has_given_up() -> None:
    # A link past give_up_after_n fails read() and wait_ready() at once, without awaiting:
    # the retry loop never yielded, and froze the event loop (the reviewer's probe counted
    # 215,271 attempts in 2 s and no tick of any other task).
    async def main() -> None:
        cfg = SensorLinkConfig(url=f"tcp://127.0.0.1:{closed_port()}", give_up_after_n=1,
                               backoff_initial_s=0.01, backoff_max_s=0.05)
        driver = LinkForceSensor(cfg, MonotonicClock())
        driver.start()
        try:
            await wait_for(lambda: driver.link.state is LinkState.FAILED, 2.0, "given up")
            calls = {"n": 0}
            inner_read = driver.read

            async def counted_read() -> ForceSample:
                calls["n"] += 1
                if calls["n"] > 5000:  # a spin: end it, or the test hangs with the loop
                    raise RuntimeError("read() retried without yielding")
                return await inner_read()

            driver.read = counted_read  # type: ignore[method-assign]
            ticks = {"n": 0}

            async def ticker() -> None:
                while True:
                    ticks["n"] += 1
                    await asyncio.sleep(0.01)

            tick_task = asyncio.create_task(ticker())
            with pytest.raises(TimeoutError):
                await asyncio.wait_for(TolerantSensor(driver).read(), 0.3)
            tick_task.cancel()
            assert ticks["n"] >= 10  # the event loop ran meanwhile
            assert calls["n"] <= 1.5 * 0.3 * cfg.rate_hz  # about once per sample period
        finally:
            await driver.close()

    run(main())


def test_tolerant_sensor_read_waits_through_a_lost_link() -> None:
    async def main() -> None:
        _cfg, printer, links = await _open(tuner=False)
        sensor, emu = links.hal.sensor, printer.emulator
        try:
            first = await sensor.read()
            await emu.sensor_endpoint.close()
            await wait_for(lambda: not sensor.link_up, 1.0, "link down")
            # The driver's own read() raises now; the HAL's read just waits.
            with pytest.raises(SensorLinkDownError):
                await links.sensor.read()
            with pytest.raises(TimeoutError):
                await asyncio.wait_for(sensor.read(), 0.3)
            assert isinstance(sensor, TolerantSensor) and sensor.link_errors_n > 0
            await emu.sensor_endpoint.start()
            again = await asyncio.wait_for(sensor.read(), 2.0)
            assert again.seq > first.seq and again.t_s > first.t_s
        finally:
            await links.close()
            await printer.close()

    run(main(), timeout_s=15.0)


def test_pty_links_without_a_plc(tmp_path: Path) -> None:
    async def main() -> None:
        cfg = _config(tuner=False).model_dump()  # with GENTLE_GAINS
        cfg["links"]["plc"] = None
        cfg["links"]["sensor"].update(url=f"serial://{tmp_path}/s.tty", format="ascii",
                                      **SENSOR_LINK)
        # (A pty ignores the baud rate; one that carries the traffic keeps the start quiet.)
        cfg["links"]["stepper"].update(url=f"serial://{tmp_path}/p.tty?baudrate=921600",
                                       **STEPPER_LINK)
        config = FcpdConfig.model_validate(cfg)
        printer = await start_emulated_printer(config, transport="pty")
        try:
            links = await open_link_hal(config, MonotonicClock(), ready_timeout_s=5.0)
            try:
                daemon = Daemon(config, links.hal, virtual_time=False, max_windows=1,
                                seed=1, stop_on_fault=True)
                result = await daemon.run()
                st = links.links_status()
            finally:
                await links.close()
        finally:
            await printer.close()
        assert [r.status for r in result.records] == ["ok"]
        assert result.records[0].head_speed_mean_mm_s == 0.0  # no PLC: speed unknown
        assert st["motion"]["state"] == "none" and st["sensor"]["bad_frames"] == 0
        assert st["sensor"]["url"].startswith("serial://")

    run(main(), timeout_s=20.0)


def test_a_rearm_before_the_queued_disarm_runs_keeps_the_drive_armed() -> None:
    # The fault's disarm is queued to the event loop; a re-arm handled before it ran was
    # undone by it: the guard armed, the drive disarmed, the motor still, no fault.
    from fcpd.hal_links import FaultSignalMotion, NoPlcMotion

    class Inner(NoPlcMotion):
        def __init__(self) -> None:
            super().__init__(MonotonicClock())
            self.flags: list[bool] = []

        def signal_fault(self, active: bool) -> None:
            self.flags.append(active)

    class Drive:
        def __init__(self) -> None:
            self.armed = True
            self.disarms: list[str] = []

        def arm(self) -> None:
            self.armed = True

        def disarm(self, reason: str) -> None:
            self.armed = False
            self.disarms.append(reason)

    async def main() -> None:
        inner, drive = Inner(), Drive()
        motion = FaultSignalMotion(inner, drive)  # type: ignore[arg-type]
        motion.signal_fault(True)  # a fault ...
        drive.arm()  # ... and a re-arm in the same pass of the event loop
        motion.signal_fault(False)
        await asyncio.sleep(0.01)
        assert drive.armed and drive.disarms == [] and inner.flags == [True, False]
        motion.signal_fault(True)  # a fault nobody re-arms: disarmed
        await asyncio.sleep(0.01)
        assert not drive.armed and drive.disarms == ["fcpd fault"]

    run(main())
