"""The force sensor over real pseudo-terminals: fault injection, the low-latency warning,
unplug and replug."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import time
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs

from fcpd.drivers import lowlatency
from fcpd.drivers.config import SensorLinkConfig
from fcpd.drivers.endpoint import PtyEndpoint
from fcpd.drivers.link import LinkState
from fcpd.drivers.messages import SensorSample, encode_sensor_sample
from fcpd.drivers.sensor import LinkForceSensor, SensorLinkDownError
from fcpd.drivers.timemap import SensorClockMap
from fcpd.hal.clock import MonotonicClock
from fcpd.hal.types import ForceSample
from tests.linkkit import FAST, run, wait_for


def _frame(i: int) -> bytes:
    return encode_sensor_sample(i, SensorSample(i, i * 1000, i * 0.01))


def test_binary_sensor_over_pty_survives_split_merged_corrupt_and_garbage(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lowlatency, "_warned", set())

    async def main() -> None:
        dev = PtyEndpoint(tmp_path / "sensor.tty")
        await dev.start()
        cfg = SensorLinkConfig(url=dev.url, rate_hz=1000, idle_timeout_s=0, **FAST)
        sensor = LinkForceSensor(cfg, MonotonicClock())
        got: list[ForceSample] = []
        sensor.push(got.append)
        with capture_logs() as logs:
            sensor.start()
            assert await sensor.link.wait_connected(3.0)
        # A pty has no serial_struct: the warning names the device, once.
        warn = [e for e in logs if e["event"].startswith("serial link may add latency")]
        assert len(warn) == 1 and warn[0]["device"] == str(tmp_path / "sensor.tty")
        assert "ASYNC_LOW_LATENCY" in warn[0]["problems"][0]

        for b in b"".join(_frame(i) for i in range(1, 6)):  # split: one byte per write
            dev.write(bytes([b]))
            await asyncio.sleep(0)
        await wait_for(lambda: bool(got) and got[-1].seq == 5, what="sample 5")
        dev.write(b"".join(_frame(i) for i in range(6, 16)))  # merged
        await wait_for(lambda: got[-1].seq == 15, what="sample 15")
        corrupt = bytearray(_frame(16))
        corrupt[7] ^= 0x40
        dev.write(b"\x00\xffnoise\xa5" + bytes(corrupt) + b"\xa5\x5a\x03"
                  + b"".join(_frame(i) for i in range(17, 31)))
        await wait_for(lambda: bool(got) and got[-1].seq == 30, what="sample 30")
        # Every frame decoded is counted; of those that came in one read only the newest
        # is handed over (the others are superseded: a loop takes one tick per read).
        assert len(got) + sensor.stats.superseded_n == 29
        counters = [round(s.force_n / 0.01) for s in got]
        seqs = [s.seq for s in got]
        assert counters == seqs and seqs == sorted(set(seqs)) and 16 not in seqs
        assert sensor.stats.missed_n == 1  # the corrupt one: a counter gap
        assert sensor.counters.bad_frames_n >= 2
        assert sensor.counters.resyncs_n >= 1
        assert sensor.counters.consecutive_bad_n == 0
        assert all(b.t_s >= a.t_s for a, b in itertools.pairwise(got))
        await sensor.close()
        await dev.close()

    run(main())


async def _stream(dev: PtyEndpoint, start: int, period_s: float = 0.002) -> None:
    i = start
    while True:
        dev.write(_frame(i))
        i += 1
        await asyncio.sleep(period_s)


def test_a_stopped_sensor_clock_is_said_and_sample_times_follow_arrival(
        tmp_path: Path) -> None:
    # The counter advances, the µs clock does not: mapped times stood nearly still (5 ms in
    # 10 s), and the loop's warm-up, ramp and windows, which run on sample time, with them.
    async def main() -> None:
        dev = PtyEndpoint(tmp_path / "sensor.tty")
        await dev.start()
        sensor = LinkForceSensor(SensorLinkConfig(url=dev.url, rate_hz=500, idle_timeout_s=0),
                                 MonotonicClock())
        # Caught after 3 rising blocks instead of 8, so the test takes 3 s, not 6.
        sensor.clock_map = SensorClockMap(rising_blocks_n=3)

        async def stream() -> None:
            for i in itertools.count(1):
                dev.write(encode_sensor_sample(i, SensorSample(i, 5000, 0.1)))
                await asyncio.sleep(0.002)

        with capture_logs() as logs:
            sensor.start()
            writer = asyncio.create_task(stream())
            assert await sensor.wait_ready(3.0)
            first = await sensor.read()
            await asyncio.sleep(3.0)
            last = await sensor.read()
        writer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await writer
        assert last.t_s - first.t_s > 1.0  # 3 s went by; a stopped map gave ~0
        warned = [e for e in logs if e["event"].startswith("sensor clock falls behind")]
        assert len(warned) == 1
        assert int(sensor.link_status()["clock_lag_resets"]) >= 2
        await sensor.close()
        await dev.close()

    run(main())


def test_pty_unplug_and_replug_reconnects_within_2_s(tmp_path: Path) -> None:
    async def main() -> None:
        path = tmp_path / "sensor.tty"
        dev = PtyEndpoint(path)
        await dev.start()
        # Default back-off (0.1 s doubling to 1 s): the production setting is under test.
        cfg = SensorLinkConfig(url=dev.url, rate_hz=500, idle_timeout_s=0)
        sensor = LinkForceSensor(cfg, MonotonicClock())
        states: list[LinkState] = []
        sensor.add_link_listener(lambda ev: states.append(ev.state))
        sensor.start()
        writer = asyncio.create_task(_stream(dev, 1))
        assert await sensor.wait_ready(3.0)
        before = await sensor.read()

        writer.cancel()
        t_unplug = time.perf_counter()
        await dev.close()  # unplug
        await wait_for(lambda: not sensor.link.connected, 2.0, "the loss to be seen")
        detect_s = time.perf_counter() - t_unplug
        with pytest.raises(SensorLinkDownError):
            await sensor.read()
        await asyncio.sleep(0.6)  # the device stays away while fcpd backs off

        dev2 = PtyEndpoint(path)  # replug: a new pty at the same path
        await dev2.start()
        t_back = time.perf_counter()
        writer = asyncio.create_task(_stream(dev2, 1))  # the sensor restarted its counter
        await wait_for(lambda: sensor.link.connected, 2.0, "the reconnect")
        reconnect_s = time.perf_counter() - t_back
        after = await sensor.read()
        assert after.seq > before.seq  # never backwards, even though the counter restarted
        assert after.seq - before.seq >= round(0.6 / cfg.period_s)  # the outage is a gap
        assert sensor.link.reconnected and sensor.link.counters.reconnects_n == 1
        assert LinkState.DISCONNECTED in states and states[-1] is LinkState.CONNECTED
        assert detect_s < 0.5 and reconnect_s < 2.0
        writer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await writer
        await sensor.close()
        await dev2.close()

    run(main())


def test_a_serial_open_that_outlives_its_timeout_leaves_the_port_free(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The timeout cancelled the wait, not the executor thread: it went on to open the port
    # (exclusive=True) for nobody, and the retries failed "Could not exclusively lock port"
    # while it held it, or until the garbage collector closed it. Now a retry waits for
    # that thread (saying so), and the port it opened is closed when it returns.
    slow = {"n": 0}
    real_tune = lowlatency.tune_serial_port

    def slow_once(port: Any, dev: str) -> list[str]:
        slow["n"] += 1
        if slow["n"] == 1:
            time.sleep(0.6)  # a hung adapter, once
        result: list[str] = real_tune(port, dev)
        return result

    monkeypatch.setattr("fcpd.drivers.link.tune_serial_port", slow_once)

    async def main() -> None:
        dev = PtyEndpoint(tmp_path / "sensor.tty")
        await dev.start()
        cfg = SensorLinkConfig(url=dev.url, rate_hz=500, idle_timeout_s=0,
                               connect_timeout_s=0.3, backoff_initial_s=0.05,
                               backoff_max_s=0.05)
        sensor = LinkForceSensor(cfg, MonotonicClock())
        errors: list[str] = []
        sensor.add_link_listener(lambda ev: errors.append(ev.error or sensor.link.last_error))
        writer = asyncio.create_task(_stream(dev, 1))
        with capture_logs():
            sensor.start()
            assert await sensor.wait_ready(3.0)
        assert slow["n"] >= 2
        assert not any("lock" in e for e in errors), errors
        assert any("the previous open has not returned yet" in e for e in errors), errors
        writer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await writer
        await sensor.close()
        await dev.close()

    run(main())


async def _hx711_over_pty(tmp_path: Path, url_options: str = ""
                          ) -> tuple[PtyEndpoint, LinkForceSensor, list[ForceSample]]:
    """An HX711-style ASCII sensor ("counter raw value" lines, 0.001 N a count, a tare of
    the first 4 samples) over a pty, connected; the samples it pushes."""
    dev = PtyEndpoint(tmp_path / "hx711.tty")
    await dev.start()
    cfg = SensorLinkConfig.model_validate({
        "url": dev.url + url_options, "format": "ascii", "rate_hz": 80,
        "scale": 0.001, "offset_n": 0.0, "idle_timeout_s": 0, **FAST,
        "ascii": {"separator": " ", "value_field": 2, "counter_field": 0},
        "tare": {"mode": "average", "samples_n": 4},
    })
    sensor = LinkForceSensor(cfg, MonotonicClock())
    got: list[ForceSample] = []
    sensor.push(got.append)
    sensor.start()
    assert await sensor.link.wait_connected(3.0)
    return dev, sensor, got


def test_ascii_sensor_over_pty_with_counter_and_average_tare(tmp_path: Path) -> None:
    async def main() -> None:
        dev, sensor, got = await _hx711_over_pty(tmp_path, "?baudrate=57600")
        # First line is dropped (it may be a tail); four tare lines of 100 counts.
        dev.write(("\n".join(["junk", *(f"{i} raw 100" for i in range(1, 5))]) + "\n")
                  .encode())
        await wait_for(lambda: sensor.tare_n == pytest.approx(0.1), what="the tare")
        # One line per write, as a sensor sends them, so each sample is handed over (of
        # lines read together only the newest is: the loop takes one tick per read).
        steps = [("5 raw 350", lambda: len(got) == 1),
                 ("5 raw 350", lambda: sensor.stats.frozen_n == 1),
                 ("7 raw 600", lambda: len(got) == 2),
                 ("bad line", lambda: sensor.counters.bad_frames_n == 1),
                 ("8 raw 1100", lambda: len(got) == 3)]
        for line, done in steps:
            dev.write(f"{line}\n".encode())
            await wait_for(done, what=f"{line!r} read")
        assert await sensor.wait_ready(2.0)
        assert sensor.stats.superseded_n == 0
        # counts * 0.001 - 0.1 tare
        assert [s.force_n for s in got] == pytest.approx([0.25, 0.5, 1.0])
        assert [s.seq for s in got] == [5, 7, 8]  # 6 never came: a gap
        assert sensor.stats.frozen_n == 1  # "5" twice: a frozen counter is not delivered
        assert sensor.stats.missed_n == 1
        assert sensor.counters.bad_frames_n == 1
        await sensor.close()
        await dev.close()

    run(main())


def test_a_tare_that_times_out_keeps_the_old_tare_and_withholds_nothing(
        tmp_path: Path) -> None:
    # A timed-out tare() raised but went on collecting: the next samples were withheld and
    # became the tare later, whatever the nozzle's load was by then.
    async def main() -> None:
        dev, sensor, got = await _hx711_over_pty(tmp_path)
        dev.write(("junk\n" + "".join(f"{i} raw 100\n" for i in range(1, 6))).encode())
        assert await sensor.wait_ready(2.0)
        assert sensor.tare_n == pytest.approx(0.1)
        with pytest.raises(TimeoutError):
            await sensor.tare(timeout_s=0.1)  # no samples meanwhile
        dev.write(b"6 raw 300\n")
        await wait_for(lambda: any(s.seq == 6 for s in got), what="the next sample")
        assert sensor.tare_n == pytest.approx(0.1)
        assert got[-1].force_n == pytest.approx(0.2)
        await sensor.close()
        await dev.close()

    run(main())


def test_ftdi_latency_timer_is_lowered_or_reported(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    timer = tmp_path / "bus" / "usb-serial" / "devices" / "ttyUSB7" / "latency_timer"
    timer.parent.mkdir(parents=True)
    timer.write_text("16\n")
    assert lowlatency.set_ftdi_latency_timer("/dev/ttyUSB7", sysfs_root=tmp_path) is None
    assert timer.read_text().strip() == "1"
    assert lowlatency.set_ftdi_latency_timer("/dev/ttyS0", sysfs_root=tmp_path) is None
    timer.write_text("16\n")

    def refuse(self: Path, *args: object, **kwargs: object) -> int:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "write_text", refuse)
    problem = lowlatency.set_ftdi_latency_timer("/dev/ttyUSB7", sysfs_root=tmp_path)
    assert problem is not None and "latency_timer is 16 ms" in problem
    assert "Permission denied" in problem
