"""Links over loopback TCP: reset, server restart, silence, idle timeout, bounded writes."""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest

from fcpd.config import FcpdConfig
from fcpd.drivers.config import LinkConfig, SensorLinkConfig
from fcpd.drivers.endpoint import TcpServerEndpoint
from fcpd.drivers.link import Link, LinkState
from fcpd.drivers.messages import SensorSample, encode_sensor_sample
from fcpd.drivers.sensor import LinkForceSensor, SensorDropoutError, SensorLinkDownError
from fcpd.hal.clock import MonotonicClock
from fcpd.hal.interfaces import FeedDrive, MotionMonitor
from fcpd.hal.types import MotionState
from fcpd.loop.control import ControlLoop
from fcpd.loop.gains import Gains
from fcpd.loop.guard import Fault, FaultKind, Guard
from fcpd.loop.watchdog import Watchdog
from tests.linkkit import FAST, closed_port, run, wait_for


async def _stream(dev: TcpServerEndpoint, period_s: float = 0.002) -> None:
    i = 1
    while True:
        dev.write(encode_sensor_sample(i, SensorSample(i, i * 2000, 0.1)))
        i += 1
        await asyncio.sleep(period_s)


def test_tcp_reset_and_server_restart_reconnect(monkeypatch: pytest.MonkeyPatch) -> None:
    async def main() -> None:
        dev = TcpServerEndpoint("127.0.0.1", 0)
        await dev.start()
        cfg = SensorLinkConfig(url=dev.url, rate_hz=500, idle_timeout_s=0)
        sensor = LinkForceSensor(cfg, MonotonicClock())
        errors: list[str] = []
        sensor.add_link_listener(
            lambda ev: errors.append(ev.error) if ev.state is LinkState.DISCONNECTED else None)
        sensor.start()
        writer = asyncio.create_task(_stream(dev))
        assert await sensor.wait_ready(3.0)
        sock = sensor.link._transport.get_extra_info("socket")  # type: ignore[union-attr]
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE) == 1

        dev.drop_peer(reset=True)  # RST: SO_LINGER 0
        await wait_for(lambda: sensor.link.counters.losses_n == 1, 2.0, "the reset")
        assert any("reset by peer" in e for e in errors), errors
        await wait_for(lambda: sensor.link.connected, 2.0, "the reconnect after RST")
        await sensor.read()
        assert sensor.link.counters.reconnects_n == 1

        port = dev.port
        writer.cancel()
        await dev.close()  # the device goes away entirely
        await wait_for(lambda: not sensor.link.connected, 2.0, "the loss")
        with pytest.raises(SensorLinkDownError):
            await sensor.read()
        await asyncio.sleep(0.5)
        dev = TcpServerEndpoint("127.0.0.1", port)
        await dev.start()
        t_back = time.perf_counter()
        writer = asyncio.create_task(_stream(dev))
        await wait_for(lambda: sensor.link.connected, 2.0, "the reconnect")
        assert time.perf_counter() - t_back < 2.0
        assert sensor.link.counters.reconnects_n == 2
        writer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await writer
        await sensor.close()
        await dev.close()

    run(main())


def test_silence_is_a_dropout_within_3_periods_then_an_idle_reconnect() -> None:
    async def main() -> None:
        dev = TcpServerEndpoint("127.0.0.1", 0)
        await dev.start()
        cfg = SensorLinkConfig(url=dev.url, rate_hz=100, idle_timeout_s=0.2, **FAST)
        sensor = LinkForceSensor(cfg, MonotonicClock())
        sensor.start()
        assert await sensor.link.wait_connected(2.0)
        dev.write(encode_sensor_sample(1, SensorSample(1, 0, 0.2)))
        await sensor.read()
        t0 = time.perf_counter()
        with pytest.raises(SensorDropoutError):
            await sensor.read()
        waited_s = time.perf_counter() - t0
        assert 0.029 <= waited_s < 0.2  # 3 periods of 10 ms, plus scheduling
        await wait_for(lambda: sensor.link.counters.idle_timeouts_n == 1, 2.0, "idle timeout")
        await wait_for(lambda: sensor.link.counters.reconnects_n == 1, 2.0, "the reconnect")
        await sensor.close()
        await dev.close()

    run(main())


class _DeafServer:
    """Accepts one connection and never reads from it."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.port = self.sock.getsockname()[1]
        self.conn: socket.socket | None = None

    def accept(self) -> None:
        self.conn, _ = self.sock.accept()
        self.conn.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.sock.close()


@pytest.mark.parametrize("overflow", ["drop_oldest", "refuse"])
def test_writes_to_a_peer_that_does_not_read_stay_bounded(overflow: str) -> None:
    async def main() -> None:
        deaf = _DeafServer()
        cfg = LinkConfig(url=f"tcp://127.0.0.1:{deaf.port}", write_buffer_bytes=1024,
                         overflow=overflow, idle_timeout_s=0, **FAST)
        link = Link(cfg, lambda data: None, name="deaf")
        link.start()
        await asyncio.get_running_loop().run_in_executor(None, deaf.accept)
        assert await link.wait_connected(2.0)
        chunk = b"x" * 100
        results = [link.write(chunk) for _ in range(100_000)]  # 10 MB
        assert link.pending_bytes <= 2 * 1024 + len(chunk)
        if overflow == "refuse":
            assert link.counters.tx_refused_n > 0 and not results[-1]
        else:
            assert link.counters.tx_dropped_n > 0 and results[-1]
        await link.close()
        assert link.state is LinkState.DISCONNECTED
        deaf.close()

    run(main())


def test_give_up_after_n_attempts_reports_failed() -> None:
    async def main() -> None:
        port = closed_port()
        cfg = LinkConfig(url=f"tcp://127.0.0.1:{port}", give_up_after_n=3, **FAST)
        link = Link(cfg, lambda data: None, name="nobody")
        link.start()
        await wait_for(lambda: link.state is LinkState.FAILED, 2.0, "failed")
        assert link.counters.connect_failures_n == 3
        assert "gave up after 3 attempts" in link.last_error
        assert not link.write(b"x")
        await link.close()
        assert link.state is LinkState.FAILED

    run(main())


def test_an_open_error_that_is_no_network_error_fails_the_link_cleanly(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # A ValueError or UnicodeError from the open ended the link's task: the link stayed
    # "connecting" for good, with no error, and close() raised it.
    async def bad_open(self: Link) -> None:
        raise UnicodeError("label too long")

    monkeypatch.setattr(Link, "_open", bad_open)

    async def main() -> None:
        link = Link(LinkConfig(url="tcp://127.0.0.1:9", **FAST), lambda data: None,
                    name="test")
        link.start()
        await wait_for(lambda: link.state is LinkState.FAILED, 1.0, "the link to fail")
        assert "label too long" in link.last_error
        await link.close()  # does not raise

    run(main())


def test_a_peer_that_accepts_and_closes_at_once_counts_as_a_failed_attempt() -> None:
    # A bridge whose device is dead accepts TCP and closes: each connect reset the failure
    # count and the back-off, and the link flapped at 10 Hz for good, never "failed".
    async def main() -> None:
        async def accept_and_close(_r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            w.close()

        server = await asyncio.start_server(accept_and_close, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        link = Link(LinkConfig(url=f"tcp://127.0.0.1:{port}", give_up_after_n=3,
                               backoff_initial_s=0.02, backoff_max_s=0.1),
                    lambda data: None, name="bridge")
        link.start()
        try:
            await wait_for(lambda: link.state is LinkState.FAILED, 2.0, "the link to give up")
            assert "closed before any data" in link.last_error
            assert link.counters.connects_n == 3
        finally:
            await link.close()
            server.close()

    run(main())


def test_wait_ready_returns_at_once_when_the_link_has_failed() -> None:
    # It waited out its whole timeout (5 s in open_link_hal) on a link that had given up.
    from fcpd.drivers.config import StepperLinkConfig
    from fcpd.drivers.factory import open_feed_drive, open_force_sensor

    async def main() -> None:
        port = closed_port()
        url = f"tcp://127.0.0.1:{port}"
        sensor = open_force_sensor(
            SensorLinkConfig(url=url, rate_hz=500.0, give_up_after_n=2, **FAST),
            MonotonicClock())
        feed = open_feed_drive(StepperLinkConfig(url=url, give_up_after_n=2, **FAST),
                               MonotonicClock())
        try:
            t0 = time.monotonic()
            ready = await asyncio.gather(sensor.wait_ready(30.0), feed.wait_ready(30.0))
            assert list(ready) == [False, False]
            assert time.monotonic() - t0 < 5.0
            assert sensor.link.state is LinkState.FAILED
            assert feed.link.state is LinkState.FAILED
        finally:
            await sensor.close()
            await feed.close()

    run(main(), timeout_s=40.0)



# -- the control loop on a sensor link -------------------------------------------------
class _TapFeed(FeedDrive):
    def __init__(self) -> None:
        self.sent: list[float] = []

    def send(self, q_mm3_s: float, t_s: float) -> None:
        self.sent.append(q_mm3_s)


class _Motion(MotionMonitor):
    def __init__(self, clock: MonotonicClock) -> None:
        self.clock = clock

    def state(self) -> MotionState:
        return MotionState(t_s=self.clock.now_s(), printing=True, head_speed_mm_s=0.0)


def _frames(first: int, n: int, *, corrupt: bool = False,
            forces_n: list[float] | None = None) -> bytes:
    out = bytearray()
    for i, k in enumerate(range(first, first + n)):
        force_n = forces_n[i] if forces_n is not None else 0.3 + 1e-4 * (k % 7)
        frame = bytearray(encode_sensor_sample(k & 0xFF, SensorSample(k, k * 1000, force_n)))
        if corrupt:
            frame[-2] ^= 0xFF  # the CRC
        out += frame
    return bytes(out)


@dataclass
class _LinkLoop:
    sensor: LinkForceSensor
    loop: ControlLoop
    guard: Guard
    feed: _TapFeed
    task: asyncio.Task[None]

    async def close(self) -> None:
        self.loop.request_stop()
        await self.task
        await self.sensor.close()


async def _link_loop(dev: TcpServerEndpoint, guard: dict[str, int],
                     **sensor: Any) -> _LinkLoop:
    """fcpd run's sensor path: a LinkForceSensor pushing to a ControlLoop with a guard."""
    clock = MonotonicClock()
    cfg = FcpdConfig().with_overrides({"guard": guard})
    scfg = SensorLinkConfig.model_validate({"url": dev.url, "idle_timeout_s": 0, **sensor})
    link_sensor = LinkForceSensor(scfg, clock)
    link_sensor.start()
    await wait_for(lambda: link_sensor.link.connected, 3.0, "the connection")
    g = Guard(cfg.guard, cfg.control.reference_n, scfg.period_s)
    feed = _TapFeed()
    loop = ControlLoop(cfg.control, cfg.window, link_sensor, feed, _Motion(clock), clock,
                       Gains(10, 20, 0, 0), wait_for_gains=False, guard=g)
    return _LinkLoop(link_sensor, loop, g, feed, asyncio.create_task(loop.run()))


async def _stream_until_fault(ll: _LinkLoop, dev: TcpServerEndpoint,
                              frame: Callable[[int], bytes], most: int) -> Fault | None:
    """Write ``frame(k)`` for k = 1, 2, ... a millisecond apart, with the watchdog running,
    until the guard latches a fault or ``most`` frames went out; return the fault."""
    watchdog = Watchdog(ll.loop, ll.loop.clock)
    watchdog.start()
    try:
        k = 1
        while ll.guard.fault is None and k < most:
            dev.write(frame(k))
            k += 1
            await asyncio.sleep(0.001)
    finally:
        watchdog.stop()
    return ll.guard.fault


def test_samples_that_queued_up_reach_the_loop_as_one_tick_and_a_burst_is_an_overrun() -> None:
    # The event loop was late to read (a stall): the samples that queued up in the socket
    # arrive in one read. The loop gets the newest as one tick, the sequence gap counts the
    # rest as missed cycles, and a gap of overrun_burst_cycles is a loop overrun. Until
    # 2026-12-20 every queued sample was a tick of its own: a burst of stale commands
    # within microseconds, no missed cycle, no overrun fault.
    async def main() -> None:
        dev = TcpServerEndpoint("127.0.0.1", 0)
        await dev.start()
        ll = await _link_loop(dev, {"dropout_periods": 1000, "overrun_burst_cycles": 10})
        loop, sensor, guard = ll.loop, ll.sensor, ll.guard
        k = 1
        for _ in range(20):  # one sample per write, as a sensor sends them
            dev.write(_frames(k, 1))
            k += 1
            await asyncio.sleep(0.002)
        await wait_for(lambda: loop.stats.ticks_n == 20, 2.0, "20 ticks")
        assert (loop.stats.missed_cycles_n, sensor.stats.superseded_n) == (0, 0)
        # Five samples queued up: one tick, four missed cycles, no fault.
        dev.write(_frames(k, 5))
        k += 5
        await wait_for(lambda: loop.stats.ticks_n == 21, 2.0, "the batch's tick")
        await asyncio.sleep(0.05)
        assert (loop.stats.ticks_n, len(ll.feed.sent)) == (21, 21)
        assert loop.stats.missed_cycles_n == 4 and sensor.stats.superseded_n == 4
        assert guard.fault is None
        # Fifteen: one tick, and fourteen cycles missed in one gap is an overrun.
        dev.write(_frames(k, 15))
        await wait_for(lambda: guard.fault is not None, 2.0, "the overrun fault")
        assert guard.fault is not None and guard.fault.kind is FaultKind.LOOP_OVERRUN
        assert guard.fault.details["missed_cycles"] == 14
        assert loop.stats.ticks_n == 22
        await ll.close()
        await dev.close()

    run(main())


def test_a_spike_in_samples_that_queued_up_still_trips_the_hard_limit() -> None:
    # Only the newest of one read is a tick; the others' forces must still meet the
    # limits (a spike to 4 N between two 0.3 N samples of one read passed unseen).
    async def main() -> None:
        dev = TcpServerEndpoint("127.0.0.1", 0)
        await dev.start()
        ll = await _link_loop(dev, {"dropout_periods": 1000})
        k = 1
        for _ in range(20):
            dev.write(_frames(k, 1))
            k += 1
            await asyncio.sleep(0.002)
        await wait_for(lambda: ll.loop.stats.ticks_n == 20, 2.0, "20 ticks")
        dev.write(_frames(k, 4, forces_n=[0.3, 4.0, 4.0, 0.3]))
        await wait_for(lambda: ll.guard.fault is not None, 2.0, "the hard-limit fault")
        fault = ll.guard.fault
        assert fault is not None and fault.kind is FaultKind.HARD_FORCE_LIMIT, fault
        assert fault.details["force_n"] == pytest.approx(4.0)
        assert ll.sensor.link_status()["superseded_samples"] == 3
        await ll.close()
        await dev.close()

    run(main())


def test_a_stream_of_corrupt_frames_is_bad_frames_not_a_dropout() -> None:
    # Frames keep arriving, none sound: with one frame a period the silence passes the
    # dropout deadline (3.5 periods) long before 20 bad frames, and the fault was always
    # reported as sensor_dropout, pointing at the wrong cause.
    async def main() -> None:
        dev = TcpServerEndpoint("127.0.0.1", 0)
        await dev.start()
        # A 200-period deadline, so that this writer's own jitter on a loaded box is no
        # dropout, and a threshold of bad frames the stream never reaches first. The
        # corrupt frames come one a period on average, as a sensor sends them: each write
        # catches up on the periods since the stream began, since one write a millisecond
        # fell below the guard's half a frame per silent period on a slow CI host.
        ll = await _link_loop(dev, {"dropout_periods": 200, "bad_frames_in_row": 100_000})
        period_s = ll.guard.period_s
        corrupt_t0: list[float] = []
        sent = [0]

        def frames(k: int) -> bytes:
            if k <= 200:
                return _frames(k, 1)
            now = time.perf_counter()
            if not corrupt_t0:
                corrupt_t0.append(now)
            n = max(1, int((now - corrupt_t0[0]) / period_s) + 1 - sent[0])
            sent[0] += n
            return _frames(k, n, corrupt=True)

        fault = await _stream_until_fault(ll, dev, frames, 4000)
        assert fault is not None and fault.kind is FaultKind.SENSOR_BAD_FRAMES, fault
        assert "no sound force sample for" in fault.message
        assert "corrupt sensor frames in a row" in fault.message
        await ll.close()
        await dev.close()

    run(main())


def test_a_force_that_overflows_its_scaling_is_a_bad_frame_never_a_nan() -> None:
    # 1.7e308 × scale -2 is -inf: it passed the decoder (finite), turned the PID's
    # filters NaN for good and the stepper driver sent FEED 0 without a fault.
    async def main() -> None:
        dev = TcpServerEndpoint("127.0.0.1", 0)
        await dev.start()
        ll = await _link_loop(dev, {"dropout_periods": 1000}, format="ascii", scale=-2.0,
                              tare={"mode": "none"})
        dev.write(b"junk\n")  # the first line may be a tail: dropped
        for i in range(200):
            dev.write(b"1.7e308\n" if i == 100 else b"-0.15%d\n" % (i % 7))
            await asyncio.sleep(0.001)
        await wait_for(lambda: ll.loop.stats.ticks_n >= 199, 3.0, "199 ticks")
        assert ll.sensor.counters.bad_frames_n == 1
        assert all(math.isfinite(q) for q in ll.feed.sent)
        assert ll.guard.fault is None and math.isfinite(ll.guard.oscillation_rms_n)
        # A run of them counts as bad frames in a row, like any corrupt frame.
        for _ in range(25):
            dev.write(b"1.7e308\n")
            await asyncio.sleep(0.001)
        await wait_for(lambda: ll.sensor.bad_frames_in_row == 25, 2.0, "25 in a row")
        await ll.close()
        await dev.close()

    run(main())


def test_an_absurd_but_finite_force_is_a_sensor_fault_and_never_a_nan_command() -> None:
    # An ASCII line reading -1e306 N passed the decoder (finite); the PID's derivative
    # made a NaN command of it (0 x inf), its integral went to 1e304, and the look-ahead
    # latched a hard-limit fault at 0.3 N, charged to the gains (a review, 2026-12-21).
    async def main() -> None:
        dev = TcpServerEndpoint("127.0.0.1", 0)
        await dev.start()
        ll = await _link_loop(dev, {"dropout_periods": 1000}, format="ascii",
                              tare={"mode": "none"})
        dev.write(b"junk\n")
        for i in range(150):
            dev.write(b"-1e306\n" if i == 100 else b"0.29%d\n" % (i % 7))
            await asyncio.sleep(0.001)
        await wait_for(lambda: ll.guard.fault is not None, 3.0, "the fault")
        fault = ll.guard.fault
        assert fault is not None and fault.kind is FaultKind.SENSOR_BAD_FRAMES, fault
        assert "beyond what the sensor can measure" in fault.message
        assert all(math.isfinite(q) for q in ll.feed.sent)
        assert math.isfinite(ll.loop.pid.integral) and abs(ll.loop.pid.integral) < 100
        await ll.close()
        await dev.close()

    run(main())


@pytest.mark.parametrize("value_changes", [True, False])
def test_a_counter_that_stops_advancing_over_the_link_is_a_frozen_sensor(
        value_changes: bool) -> None:
    # The driver drops frames that repeat the counter, so no sample reached the guard and
    # the fault was sensor_dropout, "check the sensor and its link", while frames kept
    # coming (the simulation's frozen counter was sensor_frozen; a review, 2026-12-21).
    async def main() -> None:
        dev = TcpServerEndpoint("127.0.0.1", 0)
        await dev.start()
        ll = await _link_loop(dev, {"dropout_periods": 50})  # loose, for a loaded box

        def frame(k: int) -> bytes:
            counter = min(k, 200)  # the counter stops at 200, the frames go on
            force_n = 0.3 + 1e-4 * (k % 7) if value_changes or k <= 200 else 0.3003
            return encode_sensor_sample(k & 0xFF, SensorSample(counter, k * 1000, force_n))

        fault = await _stream_until_fault(ll, dev, frame, 3000)
        assert fault is not None and fault.kind is FaultKind.SENSOR_FROZEN, fault
        assert "frames in a row with the same counter" in fault.message
        assert ll.sensor.stats.frozen_n >= 25
        await ll.close()
        await dev.close()

    run(main())


def test_in_pull_mode_a_sample_not_read_in_time_leaves_its_peak_to_the_next() -> None:
    # The one-slot mailbox replaced a sample nobody read by the next one: a spike in it
    # never met the force limits (pull mode: benchmarks, virtual time).
    from fcpd.config import SimConfig
    from fcpd.hal.sim.printer import SimulatedPrinter
    from fcpd.hal.types import ForceSample

    async def main() -> None:
        dev = TcpServerEndpoint("127.0.0.1", 0)
        await dev.start()
        sensor = LinkForceSensor(SensorLinkConfig(url=dev.url, idle_timeout_s=0,
                                                  tare={"mode": "none"}), MonotonicClock())
        sensor.start()
        await wait_for(lambda: sensor.link.connected, 3.0, "the connection")
        for i, force_n in enumerate([0.3, 4.0, 0.31]):  # one write each, none read
            dev.write(_frames(1 + i, 1, forces_n=[force_n]))
            await wait_for(lambda i=i: sensor.stats.samples_n == i + 1,  # type: ignore[misc]
                           2.0, "the sample")
        sample = await sensor.read()
        assert sample.seq == 3 and sample.force_n == pytest.approx(0.31)
        assert sample.peak_n == pytest.approx(4.0)
        await sensor.close()
        await dev.close()
        # The simulator's mailbox, on real time without push, the same.
        printer = SimulatedPrinter(SimConfig(), 1000.0, realtime=True)
        printer._fresh = asyncio.Event()  # as start() makes it, without the clock thread
        for seq, force_n in ((1, 0.3), (2, 4.0), (3, 0.31)):
            printer._deliver(ForceSample(seq * 1e-3, seq, force_n))
        sample = await printer.sensor.read()
        assert (sample.seq, sample.peak_n) == (3, 4.0)

    run(main())
