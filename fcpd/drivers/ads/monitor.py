"""The PLC as the HAL's motion monitor: configured symbols mapped to :class:`MotionState`.

:meth:`PlcMotionMonitor.state` never blocks and may be called from any thread (it returns
one immutable object that the event loop replaces). ``MotionState.t_s`` is the monotonic
time the state was last *confirmed* (a sample arrived; in on-change mode, also a heartbeat
answered), so ``clock.now_s() - state().t_s`` is its age. :meth:`PlcMotionMonitor.stale`
says whether the guard must treat the PLC as lost.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
from dataclasses import dataclass

import structlog

from fcpd.drivers.ads.ams import AdsState
from fcpd.drivers.ads.client import (
    AdsClient,
    LinkState,
    NotificationCallback,
    Subscription,
    Symbol,
)
from fcpd.drivers.ads.config import PlcConfig, SymbolRef
from fcpd.drivers.ads.errors import AdsConnectionError, AdsError, AdsTimeoutError
from fcpd.drivers.ads.notification import TransmissionMode
from fcpd.drivers.ads.plctypes import StructLayout, Value, decode_value, encode_value, type_size
from fcpd.hal.clock import Clock, MonotonicClock
from fcpd.hal.interfaces import MotionMonitor
from fcpd.hal.types import MotionState

log = structlog.get_logger("fcpd.ads.motion")

_FIELDS = ("printing", "head_speed_mm_s", "x_mm", "y_mm", "layer", "gcode_line")
# A fault-flag write the PLC lost or refused while the link stayed up is retried, 0.1 s
# doubling to 1 s: the PLC must learn of a fault even when one request goes astray.
FAULT_RETRY_S = 0.1
FAULT_RETRY_MAX_S = 1.0


def fault_retry_delay_s(failures: int) -> float:
    """The wait before retrying a fault-flag write that failed ``failures`` times in a row.
    The exponent is capped: 2 ** 1024 overflows a float, and the writer died of it after
    17 minutes of refusals."""
    return min(FAULT_RETRY_MAX_S, FAULT_RETRY_S * 2.0 ** min(failures - 1, 8))


@dataclass(frozen=True, slots=True)
class PlcMotionSnapshot:
    """Everything the guard and the status output need about the PLC at one instant."""

    motion: MotionState
    gcode_line: int
    age_s: float
    stale: bool
    link: LinkState
    plc_running: bool


class PlcMotionMonitor(MotionMonitor):
    """Follows the PLC over ADS; see the module docstring for the time semantics.

    ``await start()`` inside the daemon's event loop, ``await close()`` at the end.
    """

    def __init__(self, cfg: PlcConfig, clock: Clock | None = None,
                 client: AdsClient | None = None) -> None:
        self.cfg = cfg
        self.clock: Clock = clock or MonotonicClock()
        self.client = client or AdsClient(cfg, self.clock)
        m = cfg.motion
        self._layout = StructLayout(m.struct_fields) if m.source == "struct" else None
        self._state = MotionState(t_s=float("-inf"), printing=False, head_speed_mm_s=0.0)
        self._gcode_line = 0
        self._values: dict[str, Value] = {}
        self.samples_n = 0
        self.bad_samples_n = 0
        self.poll_errors_n = 0
        self._poll_task: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fault_wanted = False
        self._fault_written: bool | None = None
        self._fault_task: asyncio.Task[None] | None = None
        self._fault_sym: Symbol | None = None
        self._struct_sym: Symbol | None = None
        self._field_syms: dict[str, tuple[Symbol, SymbolRef]] = {}
        self._subs: list[Subscription] = []
        # The client's registration epoch of each field's (or the struct's) last sample:
        # the state is current only when every one came through the registrations now in
        # place.
        self._sample_epochs: dict[str, int] = {}

    # -- MotionMonitor ---------------------------------------------------------------------
    def state(self) -> MotionState:
        return self._state

    def age_s(self) -> float:
        """Seconds since the motion state was last confirmed (inf before the first)."""
        return self.clock.now_s() - self._state.t_s

    def stale(self) -> bool:
        """True when the PLC must be taken as lost: no fresh data within ``stale_after_s``,
        the link is not connected, or the PLC is not in RUN."""
        return (self.age_s() > self.cfg.motion.stale_after_s
                or self.client.state != LinkState.CONNECTED or not self._plc_running())

    @property
    def link_up(self) -> bool:
        """The guard's view (see :class:`MotionMonitor`): connected to a PLC in RUN.
        Staleness is the guard's own check (``[guard] motion_timeout_s`` on ``state().t_s``)."""
        return self.client.state == LinkState.CONNECTED and self._plc_running()

    def link_status(self) -> dict[str, float | int | str | bool | None]:
        """The link's state and counters as plain data, for ``links_status``."""
        out: dict[str, float | int | str | bool | None] = {
            "host": f"{self.cfg.host}:{self.cfg.tcp_port}", "age_s": self.age_s(),
            "stale": self.stale(), "samples": self.samples_n,
            "bad_samples": self.bad_samples_n, "poll_errors": self.poll_errors_n,
            "fault_flag": self._fault_written,
        }
        for key, value in self.client.status().items():
            out[key] = value if value is None or isinstance(value, int | float | str) else str(
                value)
        return out

    def snapshot(self) -> PlcMotionSnapshot:
        age = self.age_s()
        return PlcMotionSnapshot(self._state, self._gcode_line, age, self.stale(),
                                 self.client.state, self._plc_running())

    def _plc_running(self) -> bool:
        ds = self.client.device_state
        return ds is not None and ds.ads_state == AdsState.RUN

    # -- lifecycle -------------------------------------------------------------------------
    async def start(self) -> None:
        """Register the symbols and notifications, then start the link."""
        self._loop = asyncio.get_running_loop()
        m, client = self.cfg.motion, self.client
        mode = None if m.update == "poll" else (
            TransmissionMode.CYCLIC if m.update == "cyclic" else TransmissionMode.ON_CHANGE)
        if self._layout is not None:
            self._struct_sym = client.symbol(m.struct_symbol, self._layout.size)
            if mode is not None:
                self._subs.append(await client.subscribe(
                    self._struct_sym, mode, m.cycle_s, self._on_struct, m.max_delay_s))
        else:
            for name in _FIELDS:
                ref: SymbolRef | None = getattr(m, name)
                if ref is None:
                    continue
                sym = client.symbol(ref.name, type_size(ref.type))
                self._field_syms[name] = (sym, ref)
                if mode is not None:
                    self._subs.append(await client.subscribe(
                        sym, mode, m.cycle_s, self._field_callback(name), m.max_delay_s))
        if self.cfg.fault is not None:
            self._fault_sym = client.symbol(self.cfg.fault.symbol, 1)
            client.add_connect_hook(self._reassert_fault)
        if m.update == "on_change":
            # Nothing arrives while nothing moves: an answered heartbeat confirms the
            # last state is still the PLC's.
            client.add_heartbeat_listener(self._confirm)
        await client.start()
        if mode is None:
            self._poll_task = asyncio.create_task(self._poll(), name="fcpd-plc-poll")

    async def close(self) -> None:
        for task in (self._poll_task, self._fault_task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        self._poll_task = self._fault_task = None
        await self.client.close()

    # -- decoding --------------------------------------------------------------------------
    def _current(self) -> bool:
        """Whether the values held are the PLC's now: with notifications, every field (or
        the struct) has had a sample since the last reconnect or re-acquisition and every
        notification is in place; polling, every symbol has its handle (which a poll that
        succeeds needs anyway)."""
        if self._subs:
            epoch = self.client.registration_epoch
            keys = ["struct"] if self._struct_sym is not None else list(self._field_syms)
            return (all(self._sample_epochs.get(k) == epoch for k in keys)
                    and all(sub.server_handle is not None for sub in self._subs))
        return all(sym.handle is not None for sym in self._motion_syms())

    def _motion_syms(self) -> list[Symbol]:
        """The struct's symbol, or the per-field ones."""
        if self._struct_sym is not None:
            return [self._struct_sym]
        return [sym for sym, _ref in self._field_syms.values()]

    def missing_symbols(self) -> list[str]:
        """The motion symbols the PLC does not serve now (for start-up's error message)."""
        return [f"{sym.name} ({sym.error})" if sym.error else sym.name
                for sym in self._motion_syms() if sym.handle is None]

    def _confirm(self, t_s: float) -> None:
        # Only while the values are current (every notification in place, every field
        # sampled through them): heartbeats alone kept a state fresh whose symbol a
        # download had removed, or whose notification was never restored (until
        # 2026-12-20), so a dead motion feed never became plc_lost. A state first sampled
        # while the last notification was still being added is confirmed here too.
        if self._current():
            self._state = dataclasses.replace(self._state, t_s=t_s)

    def _on_struct(self, _filetime: int, data: bytes) -> None:
        assert self._layout is not None
        try:
            values = self._layout.decode(data)
        except ValueError as exc:
            self._bad(str(exc))
            return
        bad = [k for k, x in values.items() if isinstance(x, float) and not math.isfinite(x)]
        if bad:
            self._bad(f"non-finite struct field(s): {', '.join(bad)}")
            return
        m = self.cfg.motion
        for key in ("head_speed_mm_s",):
            if key in values:
                values[key] = float(values[key]) * m.speed_scale
        for key in ("x_mm", "y_mm"):
            if key in values:
                values[key] = float(values[key]) * m.position_scale
        self._publish(values, "struct")

    def _field_callback(self, name: str) -> NotificationCallback:
        def on_sample(_filetime: int, data: bytes) -> None:
            self._on_field(name, data)
        return on_sample

    def _on_field(self, name: str, data: bytes) -> None:
        _sym, ref = self._field_syms[name]
        try:
            v = decode_value(ref.type, data)
        except Exception as exc:  # struct.error on a wrong size
            self._bad(f"{ref.name}: {exc}")
            return
        if name in ("head_speed_mm_s", "x_mm", "y_mm"):
            v = float(v) * ref.scale
        if isinstance(v, float) and not math.isfinite(v):
            # Rejected before it is kept (any REAL field, layer and gcode_line too): stored,
            # it failed every later publish of the other fields, until this one sent a
            # finite value again.
            self._bad(f"{ref.name}: non-finite value {v}")
            return
        self._values[name] = v
        self._publish(self._values, name)

    def _bad(self, why: str) -> None:
        self.bad_samples_n += 1
        if self.bad_samples_n in (1, 10, 100, 1000):
            log.warning("plc motion sample rejected", why=why, count=self.bad_samples_n)

    def _publish(self, values: dict[str, Value], key: str) -> None:
        """Publish ``values``, a sample of ``key`` (a field's name, or "struct") having
        come in."""
        speed = float(values.get("head_speed_mm_s", 0.0))
        x, y = float(values.get("x_mm", 0.0)), float(values.get("y_mm", 0.0))
        if not (math.isfinite(speed) and math.isfinite(x) and math.isfinite(y)):
            self._bad(f"non-finite value: speed {speed}, x {x}, y {y}")
            return
        self._sample_epochs[key] = self.client.registration_epoch
        self.samples_n += 1
        self._gcode_line = int(values.get("gcode_line", 0))
        # A state with a field the PLC no longer sends (its symbol removed, its
        # notification lost) keeps that field's last value: it is published, but not as
        # fresh, so it ages into staleness (until 2026-12-20 the other fields' samples kept
        # it fresh for good).
        t_s = self.clock.now_s() if self._current() else self._state.t_s
        # One new immutable object, assigned once: a reader in another thread sees either
        # the previous state or this one.
        self._state = MotionState(
            t_s=t_s, printing=bool(values.get("printing", False)),
            head_speed_mm_s=speed, x_mm=x, y_mm=y, layer=int(values.get("layer", 0)))

    async def _poll(self) -> None:
        client, m = self.client, self.cfg.motion
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            if client.state == LinkState.CONNECTED:
                try:
                    if self._struct_sym is not None:
                        self._on_struct(0, await client.read_symbol(self._struct_sym))
                    else:
                        names = list(self._field_syms)
                        datas = await client.sum_read_symbols(
                            [self._field_syms[n][0] for n in names])
                        for name, data in zip(names, datas, strict=True):
                            self._on_field(name, data)
                except AdsError as exc:
                    self.poll_errors_n += 1
                    if self.poll_errors_n in (1, 10, 100, 1000):
                        log.warning("plc motion poll failed", error=str(exc),
                                    count=self.poll_errors_n)
            next_t += m.cycle_s
            delay = next_t - loop.time()
            if delay < 0:
                next_t = loop.time()
            await asyncio.sleep(max(0.0, delay))

    # -- fault flag ------------------------------------------------------------------------
    def signal_fault(self, active: bool) -> None:
        """Ask for the PLC's fault flag to be set (True) or cleared (False, on re-arm).

        Non-blocking and safe from any thread; the write happens in the event loop. Without
        a configured ``[links.plc.fault]`` this does nothing.
        """
        if self._fault_sym is None or self._loop is None:
            return
        self._fault_wanted = active
        self._loop.call_soon_threadsafe(self._kick_fault_writer)

    async def set_fault(self, active: bool) -> None:
        """Write the fault flag now; raises :class:`AdsError` if the PLC did not take it."""
        if self._fault_sym is None:
            raise AdsError("no [links.plc.fault] symbol configured")
        self._fault_wanted = active
        await self.client.write_symbol(self._fault_sym, encode_value("BOOL", active))
        self._fault_written = active

    def _kick_fault_writer(self) -> None:
        if self._fault_task is None or self._fault_task.done():
            self._fault_task = asyncio.create_task(self._fault_writer(), name="fcpd-plc-fault")

    async def _fault_writer(self) -> None:
        assert self._fault_sym is not None
        failures = 0
        while self._fault_written != self._fault_wanted:
            wanted = self._fault_wanted
            try:
                await self.client.write_symbol(self._fault_sym, encode_value("BOOL", wanted))
            except AdsError as exc:
                failures += 1
                if failures in (1, 10, 100) or failures % 1000 == 0:
                    log.error("plc fault flag not written; retrying",
                              symbol=self._fault_sym.name, wanted=wanted, error=str(exc),
                              attempts=failures)
                if self.client.state != LinkState.CONNECTED:
                    return  # the connect hook writes it once the link is back
                # The link is up (heartbeats answered) but this write was lost or refused:
                # nothing else would write it again, and the PLC must learn of the fault.
                await asyncio.sleep(fault_retry_delay_s(failures))
                continue
            self._fault_written = wanted

    async def _reassert_fault(self) -> None:
        """After a reconnect the PLC may have restarted: set an active fault again. A
        cleared fault is never written here, so a reconnect cannot release a paused print.
        A write the PLC refuses is handed to the retrying writer (until 2026-12-20 it was
        written once, and one error answer left the PLC without the flag)."""
        self._fault_written = None
        if self._fault_wanted and self._fault_sym is not None:
            try:
                await self.client.write_symbol(self._fault_sym, encode_value("BOOL", True))
            except (AdsTimeoutError, AdsConnectionError):
                raise
            except AdsError as exc:
                log.error("plc fault flag not written after the reconnect; retrying",
                          symbol=self._fault_sym.name, error=str(exc))
                # Once the link is up (this hook runs while it connects): the writer stops
                # when it finds the link down.
                assert self._loop is not None
                self._loop.call_later(FAULT_RETRY_S, self._kick_fault_writer)
                return
            self._fault_written = True
