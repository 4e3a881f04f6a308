"""The daemon's HAL over real links: the force sensor, the stepper agent and the PLC.

::

    links = await open_link_hal(cfg, MonotonicClock())   # raises LinkOpenError
    try:
        result = await Daemon(cfg, links.hal, virtual_time=False, ...).run()
    finally:
        await links.close()

:func:`open_link_hal` opens ``[links.sensor]`` and ``[links.stepper]`` (both required) and
``[links.plc]`` (optional), and waits until each is ready: the sensor connected, tared and
streaming, the stepper agent answering, the PLC connected with a first motion state. A link
that is not ready in time is named in the :class:`LinkOpenError` with its address and what
to check, and everything opened so far is closed again.

Three adapters sit between the drivers and the daemon (docs/emulate.md, "Choices"):

* :class:`TolerantSensor` turns the sensor driver's own link errors in :meth:`read` into
  "wait for the next sample". The control loop handles only ``SensorClosedError``; an
  exception out of ``read`` would crash the control task, while a read that just waits lets
  the guard's dropout watchdog fault the way it does for any silent sensor. On real time
  the loop uses push mode and never calls ``read``; the adapter makes pull mode just as
  safe.
* :class:`FaultSignalMotion` forwards ``signal_fault`` to the PLC and, on a fault, also
  disarms the stepper drive: after a fault the drive refuses to move the motor (FEED frames
  without ENABLE) until the daemon's explicit re-arm calls ``feed.arm()``.
* :class:`NoPlcMotion` stands in when ``[links.plc]`` is not set: it reports "printing"
  with a fresh timestamp and a head speed of 0 — without a PLC fcpd does not know the head
  speed, so the windows' speed tags mean nothing and the guard cannot see a lost PLC.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import structlog

from fcpd.config import FcpdConfig
from fcpd.daemon import Hal
from fcpd.drivers.ads.client import LinkState as AdsLinkState
from fcpd.drivers.ads.monitor import PlcMotionMonitor
from fcpd.drivers.factory import open_feed_drive, open_force_sensor
from fcpd.drivers.link import LinkEvent, LinkState
from fcpd.drivers.sensor import LinkForceSensor, SensorLinkError
from fcpd.drivers.stepper import StepperFeedDrive
from fcpd.hal.clock import Clock
from fcpd.hal.interfaces import ForceSensor, MotionMonitor
from fcpd.hal.types import ForceSample, MotionState

log = structlog.get_logger("fcpd.links")

# How long open_link_hal waits for each link by default.
READY_TIMEOUT_S = 5.0


class LinkOpenError(Exception):
    """A configured link could not be opened; the message names it and what to check."""


class TolerantSensor(ForceSensor):
    """A :class:`LinkForceSensor` whose :meth:`read` waits through link errors.

    ``SensorLinkDownError`` and ``SensorDropoutError`` are logged once per outage and the
    read goes on waiting (a down link is re-checked every sample period, so this never
    spins); the guard's watchdog sees no sample and faults. Everything else — push mode,
    ``link_up``, ``bad_frames_in_row``, ``close`` — is the driver's.
    """

    def __init__(self, driver: LinkForceSensor) -> None:
        self.driver = driver
        self.link_errors_n = 0
        self._in_outage = False

    @property
    def period_s(self) -> float:
        return self.driver.period_s

    async def read(self) -> ForceSample:
        driver = self.driver
        while True:
            try:
                sample = await driver.read()
            except SensorLinkError as exc:
                self.link_errors_n += 1
                if not self._in_outage:
                    self._in_outage = True
                    log.warning("force sensor not delivering; waiting for samples",
                                error=str(exc))
                if not driver.link.connected:
                    # Down: read() would fail at once again. Look once per period, and
                    # yield that long even when wait_ready answers at once: for a link
                    # that has given up it does, and this loop froze the event loop.
                    clock = asyncio.get_running_loop().time
                    start_s = clock()
                    await driver.wait_ready(driver.period_s)
                    left_s = driver.period_s - (clock() - start_s)
                    if left_s > 0:
                        await asyncio.sleep(left_s)
                continue
            self._in_outage = False
            return sample

    def push(self, callback: Callable[[ForceSample], None] | None) -> bool:
        return self.driver.push(callback)

    async def close(self) -> None:
        await self.driver.close()

    @property
    def bad_frames_in_row(self) -> int:
        return self.driver.bad_frames_in_row

    @property
    def frozen_in_row(self) -> int:
        return self.driver.frozen_in_row

    @property
    def link_up(self) -> bool:
        return self.driver.link_up


class NoPlcMotion(MotionMonitor):
    """No PLC: fcpd does not know the head speed. Always "printing", speed 0, fresh."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock

    def state(self) -> MotionState:
        return MotionState(t_s=self.clock.now_s(), printing=True, head_speed_mm_s=0.0)


class FaultSignalMotion(MotionMonitor):
    """The motion monitor the daemon sees: ``inner``'s state and link, and a
    :meth:`signal_fault` that also disarms the stepper drive on a fault."""

    def __init__(self, inner: MotionMonitor, feed: StepperFeedDrive) -> None:
        self.inner = inner
        self.feed = feed
        self._loop = asyncio.get_running_loop()
        self._signals_n = 0  # every call counts: a queued disarm checks nothing came since

    def state(self) -> MotionState:
        return self.inner.state()

    @property
    def link_up(self) -> bool:
        return self.inner.link_up

    def signal_fault(self, active: bool) -> None:
        self.inner.signal_fault(active)
        self._signals_n += 1
        if active:
            # The drive's methods belong to the event loop's thread, so the disarm is
            # queued; a re-arm handled before it runs (the daemon then signals False)
            # makes it stale: run anyway, it disarmed the drive the re-arm had just armed,
            # under an armed guard (found by review 2026-12-20).
            self._loop.call_soon_threadsafe(self._disarm_unless_cleared, self._signals_n)

    def _disarm_unless_cleared(self, signal_n: int) -> None:
        if signal_n == self._signals_n:
            self.feed.disarm("fcpd fault")


@dataclass
class _Outage:
    """Down time of one link, for the status output."""

    down_since_s: float | None = None
    last_outage_s: float = math.nan
    outages_n: int = 0


@dataclass
class LinkHal:
    """The opened links and the :class:`Hal` over them; :meth:`close` closes all."""

    sensor: LinkForceSensor
    feed: StepperFeedDrive
    plc: PlcMotionMonitor | None
    clock: Clock
    outages: dict[str, _Outage] = field(default_factory=dict)
    hal: Hal = field(init=False)

    def __post_init__(self) -> None:
        inner = self.plc if self.plc is not None else NoPlcMotion(self.clock)
        self.hal = Hal(TolerantSensor(self.sensor), self.feed,
                       FaultSignalMotion(inner, self.feed), self.clock,
                       links_status=self.links_status)

    def links_status(self) -> dict[str, dict[str, Any]]:
        """Per link (``sensor``, ``feed``, ``motion``) its state and counters, as plain
        numbers and strings (the daemon's snapshot merges this into ``links``)."""
        out: dict[str, dict[str, Any]] = {
            "sensor": dict(self.sensor.link_status()),
            "feed": dict(self.feed.link_status()),
            "motion": (dict(self.plc.link_status()) if self.plc is not None else
                       {"state": "none", "note": "no PLC: fcpd does not know the head speed"}),
        }
        for name, o in self.outages.items():
            out[name]["outages"] = o.outages_n
            out[name]["last_outage_s"] = o.last_outage_s
        return out

    def _track(self, name: str) -> Callable[[bool], None]:
        outage = self.outages.setdefault(name, _Outage())

        def on_state(up: bool) -> None:
            now = self.clock.now_s()
            if not up and outage.down_since_s is None:
                outage.down_since_s = now
            elif up and outage.down_since_s is not None:
                outage.last_outage_s = now - outage.down_since_s
                outage.outages_n += 1
                outage.down_since_s = None
                log.info("link back", link=name, outage_s=round(outage.last_outage_s, 3))

        return on_state

    async def close(self) -> None:
        """Stop the motor (best effort) and close every link; safe to call twice."""
        await self.feed.close()
        await self.sensor.close()
        if self.plc is not None:
            await self.plc.close()


def _check_sensor_hint(sensor: LinkForceSensor) -> str:
    if not sensor.link.connected:
        return ("check that the sensor is powered and plugged in (or that `fcpd emulate`"
                " runs), and [links.sensor] url")
    if sensor.counters.bad_frames_n or sensor.counters.resyncs_n:
        return ("bytes arrive but no valid sample: check [links.sensor] format"
                f" ({sensor.cfg.format}) and the baud rate")
    taring = sensor.taring_n
    if taring is not None:
        return (f"still taring: {taring} of [links.sensor.tare] samples_n ="
                f" {sensor.cfg.tare.samples_n} samples so far (does the sensor stream at"
                f" rate_hz = {sensor.cfg.rate_hz:g}?)")
    return "connected but no sample arrived: check that the sensor streams"


async def open_link_hal(
    cfg: FcpdConfig, clock: Clock, ready_timeout_s: float = READY_TIMEOUT_S,
) -> LinkHal:
    """Open the configured links and wait until each is ready; see the module docstring.

    Call inside the running event loop. Raises :class:`LinkOpenError`.
    """
    links = cfg.links
    if links.sensor is None or links.stepper is None:
        missing = [n for n, v in (("sensor", links.sensor), ("stepper", links.stepper))
                   if v is None]
        raise LinkOpenError(
            f"[links.{missing[0]}] is not configured: fcpd run needs [links.sensor] and"
            " [links.stepper] (see docs/protocols.md and configs/emulated.toml)")
    mismatch = cfg.sensor_rate_mismatch()
    if mismatch is not None:
        raise LinkOpenError(mismatch)
    # An average tare withholds its samples_n samples before the first one counts: the
    # wait is that much longer (1,000 samples at 100 Hz never fit in 5 s, and the hint
    # blamed a sensor that streamed fine).
    tare = links.sensor.tare
    sensor_timeout_s = ready_timeout_s + (tare.samples_n / links.sensor.rate_hz
                                          if tare.mode == "average" else 0.0)
    sensor = open_force_sensor(links.sensor, clock)
    feed = open_feed_drive(links.stepper, clock)
    plc: PlcMotionMonitor | None = None
    try:
        if links.plc is not None:
            plc = PlcMotionMonitor(links.plc, clock)
            await plc.start()
        sensor_ok, feed_ok, plc_ok = await asyncio.gather(
            sensor.wait_ready(sensor_timeout_s), feed.wait_ready(ready_timeout_s),
            _plc_ready(plc, ready_timeout_s))
        if not sensor_ok:
            raise LinkOpenError(
                f"force sensor link {links.sensor.url} not ready after {sensor_timeout_s:g} s"
                f" (state {sensor.link.state.value}"
                f"{': ' + sensor.link.last_error if sensor.link.last_error else ''}):"
                f" {_check_sensor_hint(sensor)}")
        if not feed_ok:
            state = feed.link.state.value
            hint = ("the agent does not answer: check that fcpd-stepper (or `fcpd emulate`)"
                    " serves this address" if feed.link.connected else
                    "check that fcpd-stepper (or `fcpd emulate`) runs, and [links.stepper] url")
            raise LinkOpenError(
                f"stepper link {links.stepper.url} not ready after {ready_timeout_s:g} s"
                f" (state {state}{': ' + feed.link.last_error if feed.link.last_error else ''}"
                f"): {hint}")
        if not plc_ok:
            assert plc is not None and links.plc is not None
            c = plc.client
            m = links.plc.motion
            what = m.struct_symbol if m.source == "struct" else "the per-field symbols"
            missing = plc.missing_symbols()
            if missing and c.state == AdsLinkState.CONNECTED:
                what = f"the PLC does not serve {', '.join(missing)}"
            raise LinkOpenError(
                f"PLC link {links.plc.host}:{links.plc.tcp_port} (AMS {links.plc.target_net_id}"
                f":{links.plc.target_port}) not ready after {ready_timeout_s:g} s (state"
                f" {c.state}{': ' + c.last_error if c.last_error else ''}): check the ADS"
                f" route for {c.local.net_id} on the PLC, that the PLC is in RUN, and"
                f" [links.plc.motion] ({what})")
    except BaseException:
        await feed.close()
        await sensor.close()
        if plc is not None:
            await plc.close()
        raise
    out = LinkHal(sensor, feed, plc, clock)
    on_sensor, on_feed = out._track("sensor"), out._track("feed")

    def _sensor_event(ev: LinkEvent) -> None:
        on_sensor(ev.state is LinkState.CONNECTED)

    def _feed_event(ev: LinkEvent) -> None:
        on_feed(ev.state is LinkState.CONNECTED)

    sensor.link.add_listener(_sensor_event)
    feed.link.add_listener(_feed_event)
    if plc is not None:
        on_plc = out._track("motion")
        plc.client.add_state_listener(lambda st: on_plc(st == AdsLinkState.CONNECTED))
    log.info("links ready", sensor=links.sensor.url, stepper=links.stepper.url,
             plc=None if links.plc is None else f"{links.plc.host}:{links.plc.tcp_port}")
    return out


async def _plc_ready(plc: PlcMotionMonitor | None, timeout_s: float) -> bool:
    """Connected, in RUN, and a first motion state has arrived."""
    if plc is None:
        return True
    try:
        async with asyncio.timeout(timeout_s):
            while plc.stale():  # noqa: ASYNC110 - the monitor has no "fresh" event
                await asyncio.sleep(0.01)
    except TimeoutError:
        return False
    return True
