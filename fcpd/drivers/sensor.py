"""The force sensor over a serial or TCP link (ASCII lines or fcpd's binary frame).

Samples. Each decoded sample becomes a :class:`ForceSample`:

* ``force_n = value * scale + offset_n - tare_n``;
* ``t_s``: binary frames carry the sensor's clock, mapped onto the daemon's clock by
  :class:`SensorClockMap`; ASCII lines carry none, so their arrival time is used;
* ``seq``: from the sensor's sample counter when it sends one (binary always; ASCII if
  ``counter_field`` is set), so lost samples are gaps; otherwise +1 per line. A frozen
  counter (the same value again) is not delivered, so a sensor stuck re-sending one
  sample shows up as a dropout. After a reconnect or a sensor restart, ``seq`` jumps by
  the sample periods that passed, and never goes backwards.

Delivery. The newest sample waits in a one-slot mailbox for :meth:`read`; with
:meth:`push` it is handed to the callback straight from the transport's ``data_received``
(the lowest-latency path, on the event loop's thread).

Dropout, as the safety guard sees it:

* :meth:`read` raises :class:`SensorLinkDownError` as soon as the link is not connected (and
  while it waits, the moment it drops), and :class:`SensorDropoutError` when no sample came
  for ``dropout_periods`` sample periods (3 by default);
* the link's state changes reach :meth:`add_link_listener` listeners at once;
* :attr:`counters` (decoder: bad frames, resyncs, ``consecutive_bad_n``) and
  :attr:`stats` (samples, counter gaps, frozen counters, sensor restarts) are plain
  counters the guard can poll.

Tare (``[links.sensor.tare]``) runs when the link first connects, and again on
:meth:`tare`: ``average`` withholds the first ``samples_n`` samples and takes their mean
as zero; ``command`` sends the configured command and the sensor zeroes itself. A
reconnect does not re-tare (the nozzle may be loaded then).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass

import structlog

from fcpd.drivers.config import SensorLinkConfig
from fcpd.drivers.framing import DecoderCounters
from fcpd.drivers.link import Link, LinkEvent, LinkListener, LinkState
from fcpd.drivers.sensor_decoders import (
    AsciiLineDecoder,
    BinarySampleDecoder,
    RawSample,
    SampleDecoder,
)
from fcpd.drivers.timemap import SensorClockMap
from fcpd.hal.clock import Clock
from fcpd.hal.interfaces import ForceSensor, SensorClosedError
from fcpd.hal.types import ForceSample, with_superseded_peak

log = structlog.get_logger("fcpd.links")


class SensorLinkError(Exception):
    """The sensor cannot deliver a sample now (the daemon should stop extruding)."""


class SensorLinkDownError(SensorLinkError):
    """The sensor's link is not connected."""


class SensorDropoutError(SensorLinkError):
    """The link is up but no sample arrived within ``dropout_periods`` sample periods."""


@dataclass(slots=True)
class SensorStats:
    samples_n: int = 0  # delivered
    missed_n: int = 0  # samples the sensor counted that never arrived (counter gaps)
    frozen_n: int = 0  # samples dropped because the counter did not advance
    sensor_restarts_n: int = 0  # the counter or the clock jumped backwards
    push_errors_n: int = 0
    # Samples that arrived in one read with a newer one (the event loop was late to read):
    # only the newest is handed over; the loop counts the rest as missed cycles.
    superseded_n: int = 0


class LinkForceSensor(ForceSensor):
    """A :class:`ForceSensor` behind a :class:`Link`; build it with
    :func:`fcpd.drivers.factory.open_force_sensor`."""

    def __init__(self, cfg: SensorLinkConfig, clock: Clock) -> None:
        self.cfg = cfg
        self.clock = clock
        # A value whose force overflows its scaling (1.7e308 × 2) is a bad frame: counted
        # by the decoder with the others, never a force (a NaN in the PID stopped the
        # drive silently, found by review 2026-12-20).
        def value_ok(value: float) -> bool:
            return math.isfinite(value * cfg.scale + cfg.offset_n)

        self.decoder: SampleDecoder = (
            BinarySampleDecoder(value_ok) if cfg.format == "binary"
            else AsciiLineDecoder(cfg.ascii, value_ok))
        self.link = Link(cfg, self._on_bytes, name="sensor", clock=clock)
        self.link.on_connect(self._before_connect)
        self.link.add_listener(self._on_link)
        self.stats = SensorStats()
        self.clock_map = SensorClockMap()
        self._lag_resets_told_n = 0
        self.tare_n = 0.0
        self._period_s = cfg.period_s
        self._seq = 0
        self._last_t_s: float | None = None
        self._last_counter: int | None = None
        # Frames in a row whose counter did not advance (dropped as not news): the guard
        # names a silence full of them sensor_frozen, not a dropout.
        self._frozen_in_row = 0
        self._last_arrival_s: float | None = None
        self._new_connection = True
        self._latest: ForceSample | None = None
        self._fresh = False
        self._wake = asyncio.Event()
        self._push: Callable[[ForceSample], None] | None = None
        self._closed = False
        self._taring: list[float] | None = None
        self._tare_done = asyncio.Event()
        self._first_connect = True
        if cfg.tare.mode != "average":
            self._tare_done.set()

    # -- ForceSensor --------------------------------------------------------------------
    @property
    def period_s(self) -> float:
        return self._period_s

    async def read(self) -> ForceSample:
        """The newest sample not yet read; see the module docstring for the errors."""
        timeout_s = self.cfg.dropout_periods * self._period_s
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            if self._closed:
                raise SensorClosedError("sensor link closed")
            if self._fresh:
                self._fresh = False
                assert self._latest is not None
                return self._latest
            if not self.link.connected:
                raise SensorLinkDownError(
                    f"sensor link {self.link.state.value}: {self.link.last_error or 'not up'}")
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise SensorDropoutError(
                    f"no force sample for {self.cfg.dropout_periods} sample periods"
                    f" ({timeout_s * 1e3:.1f} ms)")
            self._wake.clear()
            try:
                async with asyncio.timeout(remaining):
                    await self._wake.wait()
            except TimeoutError:
                continue

    def push(self, callback: Callable[[ForceSample], None] | None) -> bool:
        self._push = callback
        return True

    async def close(self) -> None:
        self._closed = True
        self._wake.set()
        await self.link.close()

    # -- extras for the daemon and the guard ------------------------------------------------
    def start(self) -> None:
        """Start the link (connects in the background)."""
        self.link.start()

    @property
    def taring_n(self) -> int | None:
        """Samples an average tare has collected so far; None when no tare is collecting."""
        taring = self._taring
        return None if taring is None else len(taring)

    async def wait_ready(self, timeout_s: float) -> bool:
        """Wait until connected, tared and one sample has arrived; False on timeout, or
        at once when the link has failed (a config error, or ``give_up_after_n`` reached)."""
        try:
            async with asyncio.timeout(timeout_s):
                while not (self.link.connected and self._tare_done.is_set()
                           and self._latest is not None):
                    if self.link.state is LinkState.FAILED:
                        return False
                    self._wake.clear()
                    await self._wake.wait()
        except TimeoutError:
            return False
        return True

    async def tare(self, timeout_s: float = 5.0) -> float:
        """Zero the sensor now (the nozzle must be unloaded); returns the tare in N."""
        mode = self.cfg.tare.mode
        if mode == "command":
            self._send_tare_command()
        elif mode == "average":
            tared = self._tare_done.is_set()  # False while the first connect's tare runs
            self._tare_done.clear()
            self._taring = []
            try:
                async with asyncio.timeout(timeout_s):
                    await self._tare_done.wait()
            except TimeoutError:
                # Too few samples in time: keep the old tare and stop collecting. Left
                # collecting, the next samples were withheld and became the tare later,
                # with whatever load the nozzle had by then. The first connect's tare,
                # though, goes on: without it the sensor has no zero at all.
                if tared:
                    self._taring = None
                    self._tare_done.set()
                raise
        return self.tare_n

    @property
    def counters(self) -> DecoderCounters:
        """Decoder counters: ``bad_frames_n``, ``resyncs_n``, ``consecutive_bad_n``..."""
        return self.decoder.counters

    @property
    def link_state(self) -> LinkState:
        return self.link.state

    @property
    def link_up(self) -> bool:
        """The guard's view: the link is connected (see :class:`ForceSensor`)."""
        return self.link.connected

    @property
    def bad_frames_in_row(self) -> int:
        """Corrupt frames (or unparsable lines) since the last good one."""
        return self.decoder.counters.consecutive_bad_n

    @property
    def frozen_in_row(self) -> int:
        """Frames since the last new sample whose counter did not advance."""
        return self._frozen_in_row

    def link_status(self) -> dict[str, float | int | str]:
        """The link's state and counters as plain data, for ``links_status``."""
        lc, dc, st = self.link.counters, self.decoder.counters, self.stats
        return {
            "state": self.link.state.value, "url": str(self.link.url),
            "last_error": self.link.last_error, "connects": lc.connects_n,
            "reconnects": lc.reconnects_n, "losses": lc.losses_n,
            "idle_timeouts": lc.idle_timeouts_n, "rx_bytes": lc.rx_bytes_n,
            "samples": st.samples_n, "missed_samples": st.missed_n,
            "frozen_samples": st.frozen_n, "sensor_restarts": st.sensor_restarts_n,
            "clock_lag_resets": self.clock_map.lag_resets_n,
            "superseded_samples": st.superseded_n,
            "frames": dc.frames_n, "bad_frames": dc.bad_frames_n,
            "bad_frames_in_row": dc.consecutive_bad_n, "resyncs": dc.resyncs_n,
            "tare_n": self.tare_n,
        }

    def add_link_listener(self, listener: LinkListener) -> None:
        self.link.add_listener(listener)

    # -- link callbacks -----------------------------------------------------------------
    def _before_connect(self) -> None:
        self.decoder.reset()
        self._last_counter = None
        self._frozen_in_row = 0
        self._new_connection = True
        self.clock_map.restart()

    def _on_link(self, event: LinkEvent) -> None:
        if event.state is not LinkState.CONNECTED:
            self._fresh = False  # a sample from before the loss is no news of the sensor
        if event.state is LinkState.CONNECTED and self._first_connect:
            self._first_connect = False
            if self.cfg.tare.mode == "command":
                self._send_tare_command()
            elif self.cfg.tare.mode == "average":
                self._taring = []
        self._wake.set()

    def _send_tare_command(self) -> None:
        raw = self.cfg.tare.command_bytes()
        if not self.link.write(raw):
            log.warning("tare command not sent: sensor link not connected")

    def _on_bytes(self, data: bytes) -> None:
        samples = self.decoder.feed(data)
        if not samples:
            return
        arrival_s = self.clock.now_s()
        # Every sample goes through the bookkeeping (counter, sequence, tare), but only the
        # newest of one read reaches the loop. Several in one read means the event loop was
        # late (a stall, a load spike): replaying them would send a burst of stale
        # commands, and their sequence gap is how the loop counts the missed cycles (and
        # the guard a loop overrun). Until 2026-12-20 all were handed over, back to back.
        # The newest carries the peak of the ones it supersedes: the guard's force limits
        # must see every sample, handed over or not.
        newest: ForceSample | None = None
        for raw in samples:
            sample = self._to_sample(raw, arrival_s)
            if sample is not None:
                if newest is not None:
                    self.stats.superseded_n += 1
                    sample = with_superseded_peak(sample, newest)
                newest = sample
        if newest is not None:
            self._deliver(newest)

    def _to_sample(self, raw: RawSample, arrival_s: float) -> ForceSample | None:
        stats = self.stats
        counter, last = raw.counter, self._last_counter
        if counter is not None and last is not None:
            modulo = self.decoder.counter_modulo
            d = (counter - last) % modulo
            if d == 0:  # the same sample again: not news
                stats.frozen_n += 1
                self._frozen_in_row += 1
                return None
            if d <= modulo // 2:
                step = d
                stats.missed_n += d - 1
            else:  # the counter went back: the sensor restarted
                stats.sensor_restarts_n += 1
                step = self._elapsed_periods(arrival_s)
        elif self._new_connection:
            step = self._elapsed_periods(arrival_s)
        else:
            step = 1
        self._new_connection = False
        self._frozen_in_row = 0
        self._last_counter = counter
        self._last_arrival_s = arrival_s
        # Time.
        t_s = arrival_s if raw.t_us is None else min(
            arrival_s, self.clock_map.map(raw.t_us, arrival_s))
        if self.clock_map.lag_resets_n > self._lag_resets_told_n:
            if self._lag_resets_told_n == 0:  # once: after that the counter says it
                log.warning("sensor clock falls behind the PC's: it runs much too slow or"
                            " has stopped; sample times follow arrival instead",
                            lag_resets=self.clock_map.lag_resets_n)
            self._lag_resets_told_n = self.clock_map.lag_resets_n
        if self._last_t_s is not None and t_s < self._last_t_s:
            t_s = self._last_t_s
        self._last_t_s = t_s
        force = raw.value * self.cfg.scale + self.cfg.offset_n
        taring = self._taring
        if taring is not None:
            taring.append(force)
            if len(taring) >= self.cfg.tare.samples_n:
                self.tare_n = sum(taring) / len(taring)
                self._taring = None
                self._tare_done.set()
                log.info("sensor tared", tare_n=round(self.tare_n, 6), samples_n=len(taring))
            self._seq += step
            return None
        self._seq += step
        return ForceSample(t_s=t_s, seq=self._seq, force_n=force - self.tare_n)

    def _elapsed_periods(self, arrival_s: float) -> int:
        """Sample periods since the last sample arrived (at least 1; 1 for the first)."""
        if self._last_arrival_s is None:
            return 1
        return max(1, round((arrival_s - self._last_arrival_s) / self._period_s))

    def _deliver(self, sample: ForceSample) -> None:
        self.stats.samples_n += 1
        if self._push is None and self._fresh and self._latest is not None:
            sample = with_superseded_peak(sample, self._latest)  # pull: not read in time
        self._latest = sample
        push = self._push
        if push is not None:
            try:
                push(sample)
            except Exception:  # the consumer's failure must not stop decoding
                self.stats.push_errors_n += 1
                log.exception("sensor push callback failed")
        else:
            self._fresh = True
        wake = self._wake
        if not wake.is_set():
            wake.set()
