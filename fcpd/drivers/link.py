"""A byte-stream link to a device, chosen by URL, kept up by fcpd.

The transports stay thin (asyncio's TCP transport, pyserial-asyncio-fast's serial transport);
fcpd owns everything the libraries leave to the application:

* **lifecycle** ``disconnected → connecting → connected``, back to ``disconnected`` on loss,
  ``failed`` after ``give_up_after_n`` failed attempts in a row or on a configuration error
  the device cannot fix (state + listeners + counters, all observable);
* **back-off** ``backoff_initial_s`` doubling to ``backoff_max_s`` between attempts; a device
  that comes back is found within the cap plus the time it takes to open;
* **bounded writes**: past ``write_buffer_bytes`` pending bytes the oldest are dropped (a
  newer command supersedes them) or the write is refused; both are counted;
* **silence** longer than ``idle_timeout_s`` counts as a dead link (half-open TCP, a hung
  adapter) and forces a reconnect;
* TCP: ``TCP_NODELAY``, keepalive probes after 1 s, ``TCP_USER_TIMEOUT``; serial:
  low latency where the device allows it (:mod:`fcpd.drivers.lowlatency`).

A link never decides anything about the printer: a link that returns is only reported
(``connection_n`` grows, ``reconnected`` is True); re-arming is the daemon's decision.
All methods run on the event loop's thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import serial
import structlog
from serial_asyncio_fast import connection_for_serial

from fcpd.drivers.config import LinkConfig
from fcpd.drivers.lowlatency import tune_serial_port, warn_once
from fcpd.drivers.url import SerialUrl, TcpUrl
from fcpd.hal.clock import Clock, MonotonicClock

log = structlog.get_logger("fcpd.links")

# Linux keepalive: first probe after 1 s idle, then every 1 s, dead after 3 unanswered.
_KEEPALIVE_IDLE_S = 1
_KEEPALIVE_INTERVAL_S = 1
_KEEPALIVE_COUNT = 3
# Unacknowledged data older than this kills the connection (Linux TCP_USER_TIMEOUT).
_USER_TIMEOUT_MS = 2000


class LinkState(StrEnum):
    DISCONNECTED = "disconnected"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """A state change, as told to listeners."""

    name: str
    state: LinkState
    t_s: float  # the link's clock
    connection_n: int  # connections made so far; > 1 means the link has reconnected
    error: str = ""


@dataclass(slots=True)
class LinkCounters:
    connects_n: int = 0
    reconnects_n: int = 0
    connect_failures_n: int = 0
    losses_n: int = 0
    idle_timeouts_n: int = 0
    rx_bytes_n: int = 0
    tx_bytes_n: int = 0
    tx_dropped_n: int = 0  # writes dropped: oldest-first on overflow, or while not connected
    tx_refused_n: int = 0  # writes refused on overflow (overflow = "refuse")


LinkListener = Callable[[LinkEvent], None]


class LinkConfigError(Exception):
    """The link cannot work as configured (the device cannot fix it); it goes ``failed``."""


class _Protocol(asyncio.Protocol):
    def __init__(self, link: Link) -> None:
        self.link = link
        self.transport: asyncio.BaseTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self.link._received(self, data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link._lost(self, exc)

    def pause_writing(self) -> None:
        self.link._paused = True

    def resume_writing(self) -> None:
        self.link._resume(self)


class Link:
    """One link, reconnecting until closed. ``on_data`` gets every chunk of received bytes
    (of any size: decoders must reassemble); it runs in the event loop's I/O callback."""

    def __init__(self, cfg: LinkConfig, on_data: Callable[[bytes], None], *, name: str,
                 clock: Clock | None = None) -> None:
        self.cfg = cfg
        self.url = cfg.parsed_url
        self.name = name
        self.clock: Clock = clock or MonotonicClock()
        self.counters = LinkCounters()
        self._on_data = on_data
        self._listeners: list[LinkListener] = []
        self._on_connect: list[Callable[[], None]] = []
        self._state = LinkState.DISCONNECTED
        self._error = ""
        self._proto: _Protocol | None = None
        # A serial open the connect timeout gave up on, still running in its thread.
        self._late_open: asyncio.Future[serial.Serial] | None = None
        self._transport: asyncio.WriteTransport | None = None
        # The most one read of this transport hands over: serial_asyncio_fast reads 1 kB
        # at a time, asyncio's TCP transport 256 kB. 0 when unknown: no read counts as
        # full (as long as that: more bytes were waiting).
        self._read_size_n = 0
        # When (event-loop time) the current run of full reads began; NaN after a short
        # read. A run that lasts is a backlog that never drains, not a stall read back.
        self.full_reads_since_s = math.nan
        self._paused = False
        self._pending: deque[bytes] = deque()
        self._pending_n = 0
        self._lost_event = asyncio.Event()
        self._last_rx_s = 0.0
        self._task: asyncio.Task[None] | None = None
        self._closing = False
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- observation ------------------------------------------------------------------
    @property
    def state(self) -> LinkState:
        return self._state

    @property
    def connected(self) -> bool:
        return self._state is LinkState.CONNECTED

    @property
    def connection_n(self) -> int:
        return self.counters.connects_n

    @property
    def reconnected(self) -> bool:
        """True once the link has come back after a loss (it never re-arms anything)."""
        return self.counters.reconnects_n > 0

    @property
    def last_error(self) -> str:
        return self._error

    def add_listener(self, listener: LinkListener) -> None:
        """Call ``listener`` on every state change (on the event loop's thread)."""
        self._listeners.append(listener)

    def on_connect(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` before each connection attempt, so a decoder can drop the
        partial frame of the previous connection before the new one's bytes arrive."""
        self._on_connect.append(callback)

    def _set_state(self, state: LinkState, error: str = "") -> None:
        if state is self._state and not error:
            return
        self._state = state
        if error:
            self._error = error
        event = LinkEvent(self.name, state, self.clock.now_s(), self.counters.connects_n, error)
        if state is LinkState.CONNECTED:
            log.info("link connected", link=self.name, url=str(self.url),
                     connection_n=event.connection_n)
        elif state in (LinkState.DISCONNECTED, LinkState.FAILED) and error:
            log.warning(f"link {state.value}", link=self.name, url=str(self.url), error=error)
        for listener in list(self._listeners):
            try:
                listener(event)
            except Exception:  # a listener's bug must not take the link down
                log.exception("link listener failed", link=self.name)

    # -- lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        """Start connecting (in the background); returns at once."""
        if self._task is None:
            self._loop = asyncio.get_running_loop()
            self._task = asyncio.create_task(self._run(), name=f"fcpd-link-{self.name}")

    async def wait_connected(self, timeout_s: float) -> bool:
        """Wait until connected; False on timeout or if the link failed."""
        done = asyncio.Event()

        def _watch(ev: LinkEvent) -> None:
            if ev.state in (LinkState.CONNECTED, LinkState.FAILED):
                done.set()

        if self.connected:
            return True
        self.add_listener(_watch)
        try:
            async with asyncio.timeout(timeout_s):
                await done.wait()
        except TimeoutError:
            pass
        finally:
            self._listeners.remove(_watch)
        return self.connected

    async def close(self) -> None:
        """Close the link and stop reconnecting; safe to call twice."""
        self._closing = True
        if self._transport is not None:
            self._transport.abort()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._state is not LinkState.FAILED:
            self._set_state(LinkState.DISCONNECTED)

    def abort(self) -> None:
        """Drop the current connection (it will be re-established)."""
        if self._transport is not None:
            self._transport.abort()

    async def _run(self) -> None:
        cfg = self.cfg
        backoff = cfg.backoff_initial_s
        failures = 0
        while not self._closing:
            self._set_state(LinkState.CONNECTING)
            try:
                async with asyncio.timeout(cfg.connect_timeout_s):
                    await self._open()
            except LinkConfigError as exc:
                self._proto = None
                self._set_state(LinkState.FAILED, str(exc))
                return
            except (UnicodeError, ValueError) as exc:
                # What the URL's checks let through but the OS cannot take (a host name
                # label over 63 characters, a serial setting the port refuses): a config
                # error, not a network one. Before, it ended this task with the link shown
                # "connecting" for good, and close() raised it.
                self._proto = None
                self._set_state(LinkState.FAILED, f"cannot open {self.url}: {_describe(exc)}")
                return
            except (OSError, TimeoutError, serial.SerialException) as exc:
                self._proto = None
                failures += 1
                err = _describe(exc)
                if self._gave_up(failures, err):
                    return
                # Log the first failure of a series loudly, the repeats quietly.
                if failures == 1:
                    self._set_state(LinkState.DISCONNECTED, err)
                else:
                    self._error = err
                    self._set_state(LinkState.DISCONNECTED)
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2.0, cfg.backoff_max_s)
                continue
            rx_before_n = self.counters.rx_bytes_n
            await self._connected_phase()
            if self._closing:
                break
            if self.counters.rx_bytes_n == rx_before_n:
                # Connected, then lost without a byte: a peer that accepts and closes (a
                # bridge whose device is dead) is no working link. Counted as a failed
                # attempt, so the back-off grows and give_up_after_n applies; it used to
                # reset both, and such a link flapped at 10 Hz for good.
                failures += 1
                if self._gave_up(failures, "each connection closed before any data came"):
                    return
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2.0, cfg.backoff_max_s)
                continue
            failures = 0
            backoff = cfg.backoff_initial_s
            await asyncio.sleep(cfg.backoff_initial_s)

    def _gave_up(self, failures: int, why: str) -> bool:
        """Count a failed attempt (the ``failures``-th in a row); past ``give_up_after_n``
        the link is failed, and True is returned."""
        self.counters.connect_failures_n += 1
        give_up_n = self.cfg.give_up_after_n
        if give_up_n and failures >= give_up_n:
            self._set_state(LinkState.FAILED, f"gave up after {failures} attempts: {why}")
            return True
        return False

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        proto = _Protocol(self)
        url = self.url
        for cb in list(self._on_connect):
            cb()
        # Bytes may arrive before the open returns (TCP): this protocol is current already.
        self._proto = proto
        self._lost_event.clear()
        if isinstance(url, TcpUrl):
            transport, _ = await loop.create_connection(lambda: proto, url.host, url.port)
            _tune_tcp(transport)
        else:
            late = self._late_open
            if late is not None and not late.done():
                # Opening again while that thread holds the port's exclusive lock failed
                # with "Could not exclusively lock port", which sent the operator looking
                # for another process.
                raise OSError(f"{url.path}: the previous open has not returned yet (a hung"
                              " adapter or driver?)")
            opening = loop.run_in_executor(None, _open_serial, url)
            try:
                # Shielded: a timeout cannot stop the thread, which then opened the port
                # for nobody; it is closed as soon as the thread returns it.
                port = await asyncio.shield(opening)
            except asyncio.CancelledError:
                self._late_open = opening
                opening.add_done_callback(_close_late_port)
                raise
            transport, _ = await connection_for_serial(loop, lambda: proto, port)
        assert isinstance(transport, asyncio.WriteTransport)
        self._read_size_n = _read_size(transport)
        self.full_reads_since_s = math.nan
        transport.set_write_buffer_limits(high=self.cfg.write_buffer_bytes,
                                          low=self.cfg.write_buffer_bytes // 4)
        self._transport = transport
        self._paused = False
        self._pending.clear()
        self._pending_n = 0

    async def _connected_phase(self) -> None:
        c = self.counters
        c.connects_n += 1
        if c.connects_n > 1:
            c.reconnects_n += 1
        self._last_rx_s = asyncio.get_running_loop().time()
        self._error = ""
        self._set_state(LinkState.CONNECTED)
        idle_s = self.cfg.idle_timeout_s
        try:
            while True:
                if idle_s <= 0:
                    await self._lost_event.wait()
                    break
                loop = asyncio.get_running_loop()
                wait_s = self._last_rx_s + idle_s - loop.time()
                if wait_s > 0:
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(wait_s):
                            await self._lost_event.wait()
                    if self._lost_event.is_set():
                        break
                    continue
                c.idle_timeouts_n += 1
                self._error = f"no data for {idle_s} s"
                if self._transport is not None:
                    self._transport.abort()
                await self._lost_event.wait()
                break
        finally:
            transport, self._transport, self._proto = self._transport, None, None
            if transport is not None and not transport.is_closing():
                transport.abort()
            self._pending.clear()
            self._pending_n = 0
        c.losses_n += 1
        if not self._closing:
            self._set_state(LinkState.DISCONNECTED, self._error or "connection closed")

    # -- protocol callbacks -----------------------------------------------------------
    @property
    def last_read_full(self) -> bool:
        """Whether the last read was as long as the transport's largest."""
        return not math.isnan(self.full_reads_since_s)

    @property
    def full_reads_for_s(self) -> float:
        """How long reads have come full, up to the last one (0 after a short read)."""
        if not self.last_read_full:
            return 0.0
        return self._last_rx_s - self.full_reads_since_s

    def _received(self, proto: _Protocol, data: bytes) -> None:
        if proto is not self._proto:
            return
        self.counters.rx_bytes_n += len(data)
        assert self._loop is not None
        self._last_rx_s = self._loop.time()
        if not 0 < self._read_size_n <= len(data):
            self.full_reads_since_s = math.nan
        elif not self.last_read_full:
            self.full_reads_since_s = self._last_rx_s
        self._on_data(data)

    def _lost(self, proto: _Protocol, exc: Exception | None) -> None:
        if proto is not self._proto:
            return
        if exc is not None and not self._closing:
            self._error = _describe(exc)
        elif not self._error.startswith("no data"):
            self._error = "closed by the peer"
        self._lost_event.set()

    def _resume(self, proto: _Protocol) -> None:
        if proto is not self._proto:
            return
        self._paused = False
        transport = self._transport
        while self._pending and transport is not None and not self._paused:
            data = self._pending.popleft()
            self._pending_n -= len(data)
            transport.write(data)
            self.counters.tx_bytes_n += len(data)

    # -- writing ----------------------------------------------------------------------
    def write(self, data: bytes) -> bool:
        """Queue ``data`` for sending without blocking; False if it was not accepted
        (not connected, or the buffer is full and ``overflow = "refuse"``)."""
        transport = self._transport
        c = self.counters
        if transport is None or transport.is_closing() or self._state is not (
                LinkState.CONNECTED):
            c.tx_dropped_n += 1
            return False
        if not self._paused:
            transport.write(data)
            c.tx_bytes_n += len(data)
            return True
        # The transport is above its high-water mark: hold the newest bytes ourselves.
        if self.cfg.overflow == "refuse":
            c.tx_refused_n += 1
            return False
        self._pending.append(data)
        self._pending_n += len(data)
        while self._pending_n > self.cfg.write_buffer_bytes and len(self._pending) > 1:
            old = self._pending.popleft()
            self._pending_n -= len(old)
            c.tx_dropped_n += 1
        return True

    @property
    def pending_bytes(self) -> int:
        """Bytes waiting: in the transport's buffer plus fcpd's own overflow queue."""
        transport = self._transport
        size = transport.get_write_buffer_size() if transport is not None else 0
        return size + self._pending_n


def _describe(exc: BaseException) -> str:
    if isinstance(exc, TimeoutError):
        return "timed out connecting"
    text = str(exc) or type(exc).__name__
    return text


def _read_size(transport: asyncio.BaseTransport) -> int:
    """How many bytes one read of ``transport`` hands over at most; 0 if it does not say.
    (Neither transport publishes it: serial_asyncio_fast's ``_max_read_size``, asyncio's
    selector transport's ``max_size``.)"""
    for name in ("_max_read_size", "max_size"):
        size = getattr(transport, name, None)
        if isinstance(size, int) and size > 0:
            return size
    return 0


def _close_late_port(opening: asyncio.Future[serial.Serial]) -> None:
    """Close a port whose open finished after the link stopped waiting for it."""
    if not opening.cancelled() and opening.exception() is None:
        opening.result().close()


def _open_serial(url: SerialUrl) -> serial.Serial:
    """Open and tune a serial port (blocking: runs in an executor thread)."""
    try:
        port = serial.Serial(url.path, baudrate=url.baudrate, exclusive=True, timeout=0)
    except ValueError as exc:  # pyserial's word for a setting the port cannot take
        raise LinkConfigError(f"{url.path}: {exc}") from exc
    try:
        problems = tune_serial_port(port, url.path)
    except Exception:
        port.close()
        raise
    warn_once(url.path, problems)
    return port


def _tune_tcp(transport: asyncio.BaseTransport) -> None:
    sock = transport.get_extra_info("socket")
    if sock is None:
        return
    opts: list[tuple[int, int, int]] = [
        (socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),
        (socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1),
    ]
    for name, value in (("TCP_KEEPIDLE", _KEEPALIVE_IDLE_S),
                        ("TCP_KEEPINTVL", _KEEPALIVE_INTERVAL_S),
                        ("TCP_KEEPCNT", _KEEPALIVE_COUNT),
                        ("TCP_USER_TIMEOUT", _USER_TIMEOUT_MS)):
        if hasattr(socket, name):
            opts.append((socket.IPPROTO_TCP, getattr(socket, name), value))
    for level, opt, value in opts:
        with contextlib.suppress(OSError):
            sock.setsockopt(level, opt, value)
