"""An asyncio ADS client: one AMS/TCP connection, requests multiplexed by invoke id.

The TwinCAT router takes one TCP connection per host, so everything (requests, the
ReadState heartbeat, the symbol-version watch, notifications) shares one connection. The
client owns its reconnect loop: on a drop it backs off (0.1 s doubling to a cap),
reconnects, re-acquires every registered symbol handle and re-adds every subscription. It
reports its state and never decides anything about extrusion: a link that returns is only
reported as connected.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import struct
from collections.abc import Awaitable, Callable
from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import TypeVar

import structlog

from fcpd.drivers.ads import commands as cmd
from fcpd.drivers.ads.ams import (
    STATE_REQUEST,
    AmsAddress,
    AmsDecodeError,
    AmsFrame,
    AmsStreamDecoder,
    Command,
    IndexGroup,
    NetId,
    encode_frame,
)
from fcpd.drivers.ads.config import AdsLinkConfig
from fcpd.drivers.ads.errors import (
    ERR_SYMBOL_NOT_FOUND,
    ERR_SYMBOL_VERSION_INVALID,
    ERR_TARGET_MACHINE_NOT_FOUND,
    ERR_TARGET_PORT_NOT_FOUND,
    AdsConnectionError,
    AdsError,
    AdsProtocolError,
    AdsSymbolNotFoundError,
    AdsSymbolVersionError,
    AdsTimeoutError,
    ads_error,
)
from fcpd.drivers.ads.notification import TransmissionMode, decode_notification_stream
from fcpd.hal.clock import Clock, MonotonicClock

log = structlog.get_logger("fcpd.ads")

NotificationCallback = Callable[[int, bytes], None]
"""Called in the event loop with (FILETIME of the sample, its data)."""

_T = TypeVar("_T")
_U32 = struct.Struct("<I")
_100NS_PER_S = 10_000_000


class LinkState(StrEnum):
    """Lifecycle of the link, as the daemon sees it."""

    DISCONNECTED = "disconnected"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    FAILED = "failed"
    """``fail_after_attempts`` connects failed in a row; the client keeps retrying."""


@dataclass
class AdsLinkCounters:
    """What happened on the link since the client started (for status and metrics)."""

    connects: int = 0
    reconnects: int = 0
    connect_failures: int = 0
    requests: int = 0
    timeouts: int = 0
    heartbeat_misses: int = 0
    heartbeat_losses: int = 0
    resyncs: int = 0
    bad_bytes: int = 0
    malformed_responses: int = 0
    late_responses: int = 0
    unexpected_frames: int = 0
    notifications: int = 0
    bad_notifications: int = 0
    unknown_notifications: int = 0
    callback_errors: int = 0
    symbol_version_changes: int = 0
    reacquisitions: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class Symbol:
    """A PLC variable whose handle the client keeps valid across reconnects and online
    changes. ``error`` holds why the last acquisition failed (e.g. a wrong name)."""

    def __init__(self, name: str, size: int) -> None:
        if size <= 0:
            raise ValueError(f"symbol {name!r}: size must be positive, got {size}")
        try:
            self.encoded = name.encode("ascii") + b"\0"
        except UnicodeEncodeError:
            raise ValueError(f"symbol {name!r}: PLC symbol names are ASCII") from None
        self.name = name
        self.size = size
        self.handle: int | None = None
        self.error: AdsError | None = None

    def __repr__(self) -> str:
        return f"Symbol({self.name!r}, size={self.size}, handle={self.handle})"


class Subscription:
    """A device notification the client re-adds after every reconnect and online change."""

    def __init__(self, symbol: Symbol, mode: TransmissionMode, cycle_s: float,
                 max_delay_s: float, callback: NotificationCallback) -> None:
        self.symbol = symbol
        self.mode = mode
        self.cycle_s = cycle_s
        self.max_delay_s = max_delay_s
        self.callback = callback
        self.server_handle: int | None = None
        self.error: AdsError | None = None  # why the last add failed


@dataclass
class _Pending:
    command: int
    future: asyncio.Future[tuple[int, bytes]]
    # Runs synchronously when the answer arrives, before any later frame is handled: an
    # AddDeviceNotification answer must map its handle before the first sample arrives.
    on_answer: Callable[[int, bytes], None] | None = None


class _Connection(asyncio.Protocol):
    """One TCP connection; hands every decoded frame to the client."""

    def __init__(self, client: AdsClient) -> None:
        self._client = client
        self.decoder = AmsStreamDecoder()
        self.transport: asyncio.Transport | None = None
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        d = self.decoder
        bad0, re0 = d.bad_bytes, d.resyncs
        frames = d.feed(data)
        c = self._client.counters
        c.bad_bytes += d.bad_bytes - bad0
        c.resyncs += d.resyncs - re0
        for frame in frames:
            self._client._on_frame(self, frame)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed.done():
            self.closed.set_result(None)
        self._client._on_lost(self, exc)

    def write(self, data: bytes) -> None:
        if self.transport is None or self.transport.is_closing():
            raise AdsConnectionError("connection is closing")
        self.transport.write(data)

    def abort(self) -> None:
        if self.transport is not None:
            self.transport.abort()


def _tune_socket(sock: socket.socket | None) -> None:
    """No Nagle delay on small requests; TCP keepalive so a half-open link is noticed even
    with the heartbeat off (the heartbeat is the fast path; keepalive the backstop)."""
    if sock is None:
        return
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for opt, value in (("TCP_KEEPIDLE", 2), ("TCP_KEEPINTVL", 1), ("TCP_KEEPCNT", 3)):
        if hasattr(socket, opt):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, opt), value)


def net_id_of_local_address(local_ip: str) -> NetId:
    """The AMS NetId TwinCAT's convention gives this PC: its IPv4 address plus ``.1.1``.

    An IPv6 address has none: :class:`AdsConnectionError` asks for ``local_net_id``.
    """
    try:
        return NetId.parse(local_ip + ".1.1")
    except ValueError:
        raise AdsConnectionError(
            f"connected from {local_ip}, an address no AMS NetId can be derived from: set"
            " [links.plc] local_net_id (the NetId of the PLC's route for this PC)") from None


class AdsClient:
    """ADS over one AMS/TCP connection, kept alive by the client itself.

    Call :meth:`start` inside a running event loop, then use the request methods; each
    raises an :class:`~fcpd.drivers.ads.errors.AdsError` subclass whose message says what
    to check. :meth:`symbol` and :meth:`subscribe` register objects the client restores by
    itself after a reconnect or a symbol-version change.
    """

    def __init__(self, cfg: AdsLinkConfig, clock: Clock | None = None) -> None:
        self.cfg = cfg
        self.clock: Clock = clock or MonotonicClock()
        self.counters = AdsLinkCounters()
        self.target = AmsAddress(NetId.parse(cfg.target_net_id), cfg.target_port)
        self._local_net_id: NetId | None = (
            NetId.parse(cfg.local_net_id) if cfg.local_net_id else None)
        self.state = LinkState.DISCONNECTED
        self.last_error: str | None = None
        self.device_info: cmd.DeviceInfo | None = None
        self.device_state: cmd.DeviceState | None = None
        self.symbol_version: int | None = None
        self.last_heartbeat_s: float | None = None
        self._conn: _Connection | None = None
        self._pending: dict[int, _Pending] = {}
        self._notes: dict[int, NotificationCallback] = {}
        self._invoke_id = 0
        self._symbols: list[Symbol] = []
        self._subs: list[Subscription] = []
        self._state_listeners: list[Callable[[LinkState], None]] = []
        self._heartbeat_listeners: list[Callable[[float], None]] = []
        self._connect_hooks: list[Callable[[], Awaitable[None]]] = []
        self._supervisor: asyncio.Task[None] | None = None
        self._connected_once = False
        self._closing = False
        self._reacquire_lock: asyncio.Lock | None = None
        self._state_changed: asyncio.Event | None = None
        # Counts the registrations' lives: one more at every connection lost and at the
        # start of every restore (connect, online change). A notification that arrived in
        # this epoch was sent through this epoch's registrations.
        self.registration_epoch = 0
        self._version_read_errors = 0  # error answers to the version watch's reads

    # -- addresses and observation ---------------------------------------------------------
    @property
    def local(self) -> AmsAddress:
        """The AMS address fcpd claims (the one the PLC's route must name)."""
        net = self._local_net_id or NetId.parse("0.0.0.0.1.1")
        return AmsAddress(net, self.cfg.local_port)

    def add_state_listener(self, callback: Callable[[LinkState], None]) -> None:
        """Call ``callback(state)`` on every state change (in the event loop)."""
        self._state_listeners.append(callback)

    def add_heartbeat_listener(self, callback: Callable[[float], None]) -> None:
        """Call ``callback(t_s)`` on every answered heartbeat (monotonic time)."""
        self._heartbeat_listeners.append(callback)

    def add_connect_hook(self, hook: Callable[[], Awaitable[None]]) -> None:
        """Await ``hook()`` after each (re)connect, once handles and notifications are back."""
        self._connect_hooks.append(hook)

    def status(self) -> dict[str, object]:
        """State, counters and what the PLC reported, for status output and metrics."""
        return {
            "state": str(self.state), "target": str(self.target), "local": str(self.local),
            "last_error": self.last_error,
            "device": str(self.device_info) if self.device_info else None,
            "ads_state": self.device_state.ads_state if self.device_state else None,
            "symbol_version": self.symbol_version, **self.counters.as_dict(),
        }

    def _set_state(self, state: LinkState) -> None:
        if state == self.state:
            return
        log.info("ads link state", state=str(state), target=str(self.target),
                 error=self.last_error if state != LinkState.CONNECTED else None)
        self.state = state
        if self._state_changed is not None:
            self._state_changed.set()
        for cb in list(self._state_listeners):
            try:
                cb(state)
            except Exception:
                log.exception("ads state listener failed")

    # -- lifecycle -------------------------------------------------------------------------
    async def start(self) -> None:
        """Start connecting in the background; returns at once."""
        if self._supervisor is not None:
            return
        self._reacquire_lock = asyncio.Lock()
        self._state_changed = asyncio.Event()
        self._supervisor = asyncio.create_task(self._supervise(), name="fcpd-ads")

    async def wait_connected(self, timeout_s: float) -> None:
        """Wait until the link is connected; raises :class:`AdsConnectionError` otherwise."""
        assert self._state_changed is not None, "start() first"
        try:
            async with asyncio.timeout(timeout_s):
                while self.state != LinkState.CONNECTED:
                    self._state_changed.clear()
                    await self._state_changed.wait()
        except TimeoutError:
            raise AdsConnectionError(
                f"not connected to {self.cfg.host}:{self.cfg.tcp_port} ({self.target}) after"
                f" {timeout_s} s; last error: {self.last_error}") from None

    async def close(self) -> None:
        """Delete notifications and release handles (best effort), then disconnect."""
        if self._closing:
            return
        self._closing = True
        if self.state == LinkState.CONNECTED:
            with contextlib.suppress(AdsError):
                for sub in self._subs:
                    if sub.server_handle is not None:
                        await self.delete_notification(sub.server_handle, timeout_s=0.2)
                for sym in self._symbols:
                    if sym.handle is not None:
                        await self.release_handle(sym.handle, timeout_s=0.2)
        sup = self._supervisor
        if sup is not None:
            sup.cancel()
        # Abort before awaiting the supervisor: Python 3.11's create_connection can swallow
        # a cancel that lands as the connection completes; the abort fails whatever the
        # supervisor then waits for, and it sees _closing.
        if self._conn is not None:
            self._conn.abort()
            self._on_lost(self._conn, None)
        if sup is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await sup
        self._set_state(LinkState.DISCONNECTED)

    def drop(self, reason: str) -> None:
        """Abort the connection now (the supervisor reconnects)."""
        conn = self._conn
        if conn is not None:
            self.last_error = reason
            log.warning("ads link dropped", reason=reason, target=str(self.target))
            conn.abort()

    async def _supervise(self) -> None:
        cfg = self.cfg
        delay_s = cfg.reconnect_initial_s
        failures = 0
        conn: _Connection | None = None
        while not self._closing:
            self._set_state(LinkState.CONNECTING)
            conn = None
            try:
                conn = await self._open()
                if self._closing:
                    break
                await self._on_connected()
            except (OSError, AdsError, TimeoutError) as exc:
                if conn is not None:
                    conn.abort()
                    self._on_lost(conn, None)
                if self._closing:
                    break
                failures += 1
                self.counters.connect_failures += 1
                self.last_error = str(exc)
                self._set_state(LinkState.FAILED if failures >= cfg.fail_after_attempts
                                else LinkState.DISCONNECTED)
                await asyncio.sleep(delay_s)
                delay_s = min(delay_s * 2, cfg.reconnect_max_s)
                continue
            failures = 0
            delay_s = cfg.reconnect_initial_s
            self.counters.connects += 1
            if self._connected_once:
                self.counters.reconnects += 1
            self._connected_once = True
            self.last_error = None
            self._set_state(LinkState.CONNECTED)
            tasks = []
            if cfg.heartbeat_interval_s > 0:
                tasks.append(asyncio.create_task(self._heartbeat(conn), name="fcpd-ads-hb"))
            if cfg.symbol_version_poll_s > 0:
                # Also when the version cannot be read: it restores what is missing.
                tasks.append(asyncio.create_task(self._version_watch(conn),
                                                 name="fcpd-ads-version"))
            try:
                await asyncio.shield(conn.closed)
            finally:
                for t in tasks:
                    t.cancel()
                for t in tasks:
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await t
            if self._closing:
                break
            if self.last_error is None:
                self.last_error = "connection closed by the PLC"
            self._set_state(LinkState.DISCONNECTED)
            await asyncio.sleep(delay_s)
        if conn is not None:
            conn.abort()

    async def _open(self) -> _Connection:
        loop = asyncio.get_running_loop()
        host, port = self.cfg.host, self.cfg.tcp_port
        try:
            async with asyncio.timeout(self.cfg.connect_timeout_s):
                transport, conn = await loop.create_connection(
                    lambda: _Connection(self), host, port)
        except TimeoutError:
            raise AdsConnectionError(
                f"no TCP connection to {host}:{port} within {self.cfg.connect_timeout_s} s:"
                " check host, network and that the PLC's firewall lets TCP 48898 in"
            ) from None
        except OSError as exc:
            # asyncio's strerror is "Connect call failed (...)": name the errno's meaning
            # ("Connection refused"), as the docs' table of messages says.
            why = os.strerror(exc.errno) if exc.errno else (exc.strerror or str(exc))
            raise AdsConnectionError(
                f"cannot connect to {host}:{port}: {why}: check host and"
                " tcp_port, and that the TwinCAT router is running") from None
        sock = transport.get_extra_info("socket")
        _tune_socket(sock)
        if self.cfg.local_net_id is None and sock is not None:
            try:
                self._local_net_id = net_id_of_local_address(sock.getsockname()[0])
            except AdsConnectionError:
                # Before, a ValueError here ended the supervisor with the socket open.
                transport.abort()
                raise
        self._conn = conn
        return conn

    def _on_lost(self, conn: _Connection, exc: Exception | None) -> None:
        if self._conn is not conn:
            return
        self._conn = None
        if exc is not None and self.last_error is None:
            self.last_error = f"connection lost: {exc}"
        pending, self._pending = self._pending, {}
        for p in pending.values():
            if not p.future.done():
                p.future.set_exception(AdsConnectionError(
                    f"connection to {self.target} lost while waiting for an answer"))
        # The PLC forgets handles and notifications with the connection (and a restarted
        # PLC has none): mark everything for re-registration.
        self._notes.clear()
        self.registration_epoch += 1
        for sym in self._symbols:
            sym.handle = None
        for sub in self._subs:
            sub.server_handle = None

    async def _on_connected(self) -> None:
        """Check the target answers, learn what it is, restore symbols and notifications."""
        self.device_state = await self.read_state()
        try:
            self.device_info = await self.read_device_info()
        except (AdsTimeoutError, AdsConnectionError):
            raise
        except AdsError as exc:
            log.warning("ads ReadDeviceInfo not answered", error=str(exc))
        if self.cfg.symbol_version_poll_s > 0:
            try:
                self.symbol_version = await self.read_symbol_version()
            except (AdsTimeoutError, AdsConnectionError):
                raise
            except AdsError as exc:
                self.symbol_version = None
                log.warning("ads symbol version not readable; the watch tries again",
                            error=str(exc))
        await self._restore_all()
        for hook in self._connect_hooks:
            try:
                await hook()
            except (AdsTimeoutError, AdsConnectionError):
                raise
            except Exception:
                log.exception("ads connect hook failed")

    async def _restore_all(self) -> None:
        # First: a first on-change sample can arrive while the rest is restored.
        self.registration_epoch += 1
        for sym in self._symbols:
            await self._acquire(sym, raise_on_error=False)
        for sub in self._subs:
            await self._arm(sub)

    def missing(self) -> list[str]:
        """The names of registered symbols without a handle and subscriptions without a
        notification on the PLC (a symbol removed by a download, a lost request)."""
        out = [sym.name for sym in self._symbols if sym.handle is None]
        out += [f"{sub.symbol.name} (notification)" for sub in self._subs
                if sub.server_handle is None and sub.symbol.handle is not None]
        return out

    async def _restore_missing(self) -> None:
        """Acquire the handles and add the notifications that are missing, nothing else
        (retried by the version watch; until 2026-12-20 they stayed missing until the next
        reconnect)."""
        assert self._reacquire_lock is not None
        async with self._reacquire_lock:
            for sym in self._symbols:
                if sym.handle is None:
                    await self._acquire(sym, raise_on_error=False)
            for sub in self._subs:
                if sub.server_handle is None:
                    await self._arm(sub)

    async def _acquire(self, sym: Symbol, *, raise_on_error: bool = True) -> None:
        try:
            sym.handle = await self.get_handle(sym.name)
            if sym.error is not None:
                log.info("ads symbol available again", symbol=sym.name)
            sym.error = None
        except (AdsTimeoutError, AdsConnectionError):
            raise
        except AdsError as exc:
            sym.handle = None
            if sym.error is None or str(sym.error) != str(exc):
                # Once per cause: the version watch retries every poll.
                log.error("ads symbol unavailable", symbol=sym.name, error=str(exc))
            sym.error = exc
            if raise_on_error:
                raise

    async def _arm(self, sub: Subscription) -> None:
        sym = sub.symbol
        if sym.handle is None:
            return
        try:
            sub.server_handle = await self.add_notification(
                IndexGroup.SYM_VALUE_BY_HANDLE, sym.handle, sym.size, sub.mode,
                sub.cycle_s, sub.max_delay_s, sub.callback, symbol=sym.name)
        except (AdsTimeoutError, AdsConnectionError):
            raise
        except AdsError as exc:
            sub.server_handle = None
            if sub.error is None or str(sub.error) != str(exc):
                # Once per cause: the version watch retries every poll.
                log.error("ads notification not added", symbol=sym.name, error=str(exc))
            sub.error = exc
            return
        sub.error = None

    async def _reacquire(self, reason: str) -> None:
        """New handles and notifications for everything registered (after an online change).

        Old handles are invalid by then; their notifications are deleted best effort.
        """
        assert self._reacquire_lock is not None
        async with self._reacquire_lock:
            log.warning("ads re-acquiring handles", reason=reason, symbols=len(self._symbols))
            for sub in self._subs:
                h, sub.server_handle = sub.server_handle, None
                if h is not None:
                    self._notes.pop(h, None)
                    with contextlib.suppress(AdsError):
                        await self.delete_notification(h)
            for sym in self._symbols:
                sym.handle = None
            await self._restore_all()
            # Counted once done: whoever sees the count also sees the new handles.
            self.counters.reacquisitions += 1

    async def _heartbeat(self, conn: _Connection) -> None:
        cfg = self.cfg
        interval_s = cfg.heartbeat_interval_s
        misses = 0
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while self._conn is conn:
            next_t += interval_s
            try:
                self.device_state = await self.read_state(timeout_s=interval_s)
            except AdsTimeoutError:
                misses += 1
                self.counters.heartbeat_misses += 1
                if misses >= cfg.heartbeat_misses:
                    self.counters.heartbeat_losses += 1
                    self.drop(f"PLC lost: {misses} heartbeats (ReadState) unanswered within"
                              f" {interval_s * 1000:.0f} ms each")
                    return
            except AdsConnectionError:
                return
            except AdsError as exc:
                misses = 0  # an error answer still proves the PLC is there
                if exc.code in (ERR_TARGET_PORT_NOT_FOUND, ERR_TARGET_MACHINE_NOT_FOUND):
                    # The router answers, but no runtime: not in RUN, whatever the last
                    # answer said (it kept showing RUN after the runtime had stopped).
                    self.device_state = None
            else:
                misses = 0
                now_s = self.clock.now_s()
                self.last_heartbeat_s = now_s
                for cb in list(self._heartbeat_listeners):
                    try:
                        cb(now_s)
                    except Exception:
                        log.exception("ads heartbeat listener failed")
            delay = next_t - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                next_t = loop.time()  # never a burst of catch-up beats

    async def _version_watch(self, conn: _Connection) -> None:
        """Each ``symbol_version_poll_s``: re-acquire everything after an online change,
        and restore whatever is missing (a symbol a download removed and brought back, a
        notification whose request was lost). The new version is kept only once the
        re-acquisition has gone through, so one lost request is retried at the next poll
        (until 2026-12-20 it was not, and neither did the watch go on after one error
        answer)."""
        self._version_read_errors = 0
        while self._conn is conn:
            await asyncio.sleep(self.cfg.symbol_version_poll_s)
            try:
                version = await self._poll_symbol_version()
                if self.symbol_version is None:
                    if version is not None:
                        # Not read at connect (one error answer): re-acquire now, since an
                        # online change may have come since the handles were taken (until
                        # 2026-12-20 the watch then never ran on this connection).
                        self.symbol_version = version
                        await self._reacquire("symbol version read late")
                        continue
                elif version is not None and version != self.symbol_version:
                    await self._reacquire(f"symbol version {self.symbol_version} -> {version}")
                    self.symbol_version = version
                    self.counters.symbol_version_changes += 1
                    continue
                if self.missing():
                    await self._restore_missing()
            except AdsConnectionError:
                return
            except (AdsTimeoutError, AdsProtocolError):
                continue  # a lost or garbled request: the next poll tries again

    async def _poll_symbol_version(self) -> int | None:
        """The symbol version now, or None after an error answer (counted, logged now and
        then). No answer (AdsTimeoutError: liveness is the heartbeat's job, and this poll
        sends nothing more), a lost connection or a garbled answer raises."""
        try:
            return await self.read_symbol_version()
        except (AdsTimeoutError, AdsConnectionError, AdsProtocolError):
            raise
        except AdsError as exc:
            self._version_read_errors += 1
            n = self._version_read_errors
            if n in (1, 10, 100) or n % 1000 == 0:
                log.warning("ads symbol version not read; the watch goes on",
                            error=str(exc), count=n)
            return None

    # -- frames ----------------------------------------------------------------------------
    def _on_frame(self, conn: _Connection, frame: AmsFrame) -> None:
        if conn is not self._conn:
            return
        h = frame.header
        if not h.is_response:
            if h.command == Command.NOTIFICATION:
                self._on_notification(frame.data)
            else:
                self.counters.unexpected_frames += 1
            return
        p = self._pending.pop(h.invoke_id, None)
        if p is None:
            self.counters.late_responses += 1  # answer after its timeout, or unsolicited
            return
        if h.command != p.command:
            self.counters.malformed_responses += 1
            if not p.future.done():
                p.future.set_exception(AdsProtocolError(
                    f"answer to invoke id {h.invoke_id} is command {h.command},"
                    f" expected {p.command}"))
            return
        if p.on_answer is not None and h.error_code == 0:
            try:
                p.on_answer(h.error_code, frame.data)
            except Exception:
                log.exception("ads answer hook failed")
        if not p.future.done():
            p.future.set_result((h.error_code, frame.data))

    def _on_notification(self, data: bytes) -> None:
        try:
            stamps = decode_notification_stream(data)
        except AmsDecodeError as exc:
            self.counters.bad_notifications += 1
            log.warning("ads bad notification frame", error=str(exc))
            return
        c = self.counters
        for stamp in stamps:
            for sample in stamp.samples:
                cb = self._notes.get(sample.handle)
                if cb is None:
                    c.unknown_notifications += 1
                    continue
                c.notifications += 1
                try:
                    cb(stamp.filetime, sample.data)
                except Exception:
                    c.callback_errors += 1
                    log.exception("ads notification callback failed")

    # -- requests --------------------------------------------------------------------------
    def _timeout_error(self, what: str, timeout_s: float) -> AdsTimeoutError:
        return AdsTimeoutError(
            f"{what}: no answer from {self.cfg.host} ({self.target}) within"
            f" {timeout_s * 1000:.0f} ms: check the route on the PLC for local NetId"
            f" {self.local.net_id} (a missing route looks exactly like this), and the target"
            f" NetId {self.target.net_id} and port {self.target.port}", 0x745)

    async def _request(self, command: Command, data: bytes, what: str, *,
                       symbol: str | None = None, timeout_s: float | None = None,
                       on_answer: Callable[[int, bytes], None] | None = None) -> bytes:
        """Send one request and return the answer after its u32 result (checked)."""
        conn = self._conn
        if conn is None:
            raise AdsConnectionError(
                f"{what}: not connected to {self.cfg.host}:{self.cfg.tcp_port}"
                f" ({self.state}); last error: {self.last_error}")
        if len(self._pending) >= self.cfg.max_pending:
            raise AdsError(f"{what}: {len(self._pending)} requests already waiting for the PLC")
        self._invoke_id = (self._invoke_id + 1) & 0xFFFFFFFF or 1
        invoke = self._invoke_id
        fut: asyncio.Future[tuple[int, bytes]] = asyncio.get_running_loop().create_future()
        self._pending[invoke] = _Pending(int(command), fut, on_answer)
        timeout_s = self.cfg.request_timeout_s if timeout_s is None else timeout_s
        self.counters.requests += 1
        try:
            conn.write(encode_frame(self.target, self.local, command, STATE_REQUEST,
                                    invoke, data))
            async with asyncio.timeout(timeout_s):
                header_error, payload = await fut
        except TimeoutError:
            self.counters.timeouts += 1
            raise self._timeout_error(what, timeout_s) from None
        finally:
            self._pending.pop(invoke, None)
        err_kw = {"symbol": symbol, "target": str(self.target),
                  "local_net_id": str(self.local.net_id)}
        if header_error:
            raise ads_error(header_error, what, **err_kw)  # type: ignore[arg-type]
        try:
            result, rest = cmd.split_result(payload)
        except AmsDecodeError as exc:
            self.counters.malformed_responses += 1
            raise AdsProtocolError(f"{what}: {exc}") from None
        if result:
            raise ads_error(result, what, **err_kw)  # type: ignore[arg-type]
        return rest

    def _decoded(self, what: str, fn: Callable[[bytes], _T], rest: bytes) -> _T:
        try:
            return fn(rest)
        except AmsDecodeError as exc:
            self.counters.malformed_responses += 1
            raise AdsProtocolError(f"{what}: {exc}") from None

    async def read_device_info(self) -> cmd.DeviceInfo:
        """Runtime version and device name (ReadDeviceInfo)."""
        rest = await self._request(Command.READ_DEVICE_INFO, b"", "ReadDeviceInfo")
        return self._decoded("ReadDeviceInfo", cmd.decode_device_info, rest)

    async def read_state(self, timeout_s: float | None = None) -> cmd.DeviceState:
        """ADS state (5 = RUN) and device state (ReadState; also the heartbeat)."""
        rest = await self._request(Command.READ_STATE, b"", "ReadState", timeout_s=timeout_s)
        return self._decoded("ReadState", cmd.decode_read_state, rest)

    async def read(self, index_group: int, index_offset: int, length: int, *,
                   what: str | None = None, symbol: str | None = None) -> bytes:
        """Read ``length`` bytes at (index group, index offset)."""
        what = what or f"Read 0x{index_group:x}:0x{index_offset:x}"
        rest = await self._request(Command.READ, cmd.read_request(index_group, index_offset,
                                                                  length), what, symbol=symbol)
        return self._decoded(what, cmd.decode_read_data, rest)

    async def write(self, index_group: int, index_offset: int, data: bytes, *,
                    what: str | None = None, symbol: str | None = None,
                    timeout_s: float | None = None) -> None:
        """Write ``data`` at (index group, index offset)."""
        what = what or f"Write 0x{index_group:x}:0x{index_offset:x}"
        await self._request(Command.WRITE, cmd.write_request(index_group, index_offset, data),
                            what, symbol=symbol, timeout_s=timeout_s)

    async def read_write(self, index_group: int, index_offset: int, read_length: int,
                         data: bytes, *, what: str | None = None,
                         symbol: str | None = None) -> bytes:
        """Write ``data`` and read up to ``read_length`` bytes back in one request."""
        what = what or f"ReadWrite 0x{index_group:x}:0x{index_offset:x}"
        rest = await self._request(
            Command.READ_WRITE, cmd.read_write_request(index_group, index_offset, read_length,
                                                       data), what, symbol=symbol)
        return self._decoded(what, cmd.decode_read_data, rest)

    async def get_handle(self, name: str) -> int:
        """A handle for symbol ``name`` (0xF003)."""
        try:
            raw = name.encode("ascii") + b"\0"
        except UnicodeEncodeError:
            raise ValueError(f"symbol {name!r}: PLC symbol names are ASCII") from None
        what = f"get handle of {name!r}"
        data = await self.read_write(IndexGroup.SYM_HANDLE_BY_NAME, 0, 4, raw, what=what,
                                     symbol=name)
        return self._decoded(what, lambda b: cmd.decode_u32(b, "handle"), data)

    async def release_handle(self, handle: int, timeout_s: float | None = None) -> None:
        """Release a handle (0xF006)."""
        await self.write(IndexGroup.SYM_RELEASE_HANDLE, 0, _U32.pack(handle),
                         what=f"release handle {handle}", timeout_s=timeout_s)

    async def read_by_handle(self, handle: int, length: int, *,
                             symbol: str | None = None) -> bytes:
        """Read a symbol's value by handle (0xF005)."""
        what = f"read {symbol!r}" if symbol else f"read handle {handle}"
        return await self.read(IndexGroup.SYM_VALUE_BY_HANDLE, handle, length, what=what,
                               symbol=symbol)

    async def write_by_handle(self, handle: int, data: bytes, *,
                              symbol: str | None = None) -> None:
        """Write a symbol's value by handle (0xF005)."""
        what = f"write {symbol!r}" if symbol else f"write handle {handle}"
        await self.write(IndexGroup.SYM_VALUE_BY_HANDLE, handle, data, what=what,
                         symbol=symbol)

    async def read_symbol_version(self) -> int:
        """The PLC's symbol version (0xF008); it changes on an online change."""
        data = await self.read(IndexGroup.SYM_VERSION, 0, 1, what="read symbol version")
        if len(data) < 1:
            self.counters.malformed_responses += 1
            raise AdsProtocolError("read symbol version: empty answer")
        return data[0]

    async def read_symbol_info(self, name: str) -> cmd.SymbolInfo:
        """Index group, offset, size and type of symbol ``name`` (0xF009)."""
        what = f"symbol info of {name!r}"
        data = await self.read_write(IndexGroup.SYM_INFO_BY_NAME_EX, 0, 0xFFFF,
                                     name.encode("ascii") + b"\0", what=what, symbol=name)
        return self._decoded(what, cmd.decode_symbol_info, data)

    async def sum_read(self, items: list[cmd.SumItem]) -> list[bytes | AdsError]:
        """Read several (ig, io, length) in one request (0xF080); per item, its data or
        the error the PLC reported for it."""
        count, read_length, write = cmd.sum_read_request(items)
        what = f"sum-read of {count} items"
        data = await self.read_write(IndexGroup.SUM_READ, count, read_length, write, what=what)
        parts = self._decoded(what, lambda b: cmd.decode_sum_read(b, items), data)
        return [d if code == 0 else ads_error(code, f"{what}, item {i}")
                for i, (code, d) in enumerate(parts)]

    async def add_notification(
        self, index_group: int, index_offset: int, length: int, mode: TransmissionMode,
        cycle_s: float, max_delay_s: float, callback: NotificationCallback, *,
        symbol: str | None = None,
    ) -> int:
        """Add a device notification; ``callback`` gets every sample. Returns its handle.

        Not re-added after a reconnect: use :meth:`subscribe` for that.
        """
        def register(_err: int, payload: bytes) -> None:
            result, rest = cmd.split_result(payload)
            if result == 0:
                self._notes[cmd.decode_u32(rest, "notification handle")] = callback

        # AdsLib sends both times in 100 ns units (not the 1 ms the spec text says).
        req = cmd.add_notification_request(
            index_group, index_offset, length, int(mode), round(max_delay_s * _100NS_PER_S),
            round(cycle_s * _100NS_PER_S))
        what = (f"add notification for {symbol!r}" if symbol
                else f"add notification 0x{index_group:x}:0x{index_offset:x}")
        rest = await self._request(Command.ADD_NOTIFICATION, req, what, symbol=symbol,
                                   on_answer=register)
        return self._decoded(what, lambda b: cmd.decode_u32(b, "notification handle"), rest)

    async def delete_notification(self, handle: int, timeout_s: float | None = None) -> None:
        """Delete a device notification."""
        self._notes.pop(handle, None)
        await self._request(Command.DELETE_NOTIFICATION, cmd.delete_notification_request(handle),
                            f"delete notification {handle}", timeout_s=timeout_s)

    # -- managed symbols -------------------------------------------------------------------
    def symbol(self, name: str, size: int) -> Symbol:
        """Register a symbol; its handle is acquired on connect and kept valid after."""
        for sym in self._symbols:
            if sym.name == name and sym.size == size:
                return sym
        sym = Symbol(name, size)
        self._symbols.append(sym)
        return sym

    async def _with_handle(self, sym: Symbol, op: Callable[[int], Awaitable[_T]]) -> _T:
        """Run ``op(handle)``; after an online change (0x711) or a handle the PLC no longer
        knows (0x710), re-acquire once and retry."""
        for attempt in range(2):
            if sym.handle is None:
                await self._acquire(sym)
            assert sym.handle is not None
            try:
                return await op(sym.handle)
            except (AdsSymbolVersionError, AdsSymbolNotFoundError) as exc:
                if attempt:
                    raise
                if exc.code == ERR_SYMBOL_VERSION_INVALID:
                    await self._reacquire(f"0x711 on {sym.name!r}")
                elif exc.code == ERR_SYMBOL_NOT_FOUND:
                    sym.handle = None
        raise AssertionError("unreachable")

    async def read_symbol(self, sym: Symbol) -> bytes:
        """A registered symbol's value."""
        return await self._with_handle(
            sym, lambda h: self.read_by_handle(h, sym.size, symbol=sym.name))

    async def write_symbol(self, sym: Symbol, data: bytes) -> None:
        """Write a registered symbol."""
        if len(data) != sym.size:
            raise ValueError(f"{sym.name!r} is {sym.size} bytes, got {len(data)}")
        await self._with_handle(sym, lambda h: self.write_by_handle(h, data, symbol=sym.name))

    async def sum_read_symbols(self, syms: list[Symbol]) -> list[bytes]:
        """All values of ``syms`` in one sum-read by handle; raises the first item error."""
        for attempt in range(2):
            for sym in syms:
                if sym.handle is None:
                    await self._acquire(sym)
            items = [cmd.SumItem(IndexGroup.SYM_VALUE_BY_HANDLE, s.handle or 0, s.size)
                     for s in syms]
            results = await self.sum_read(items)
            errors = [(s, r) for s, r in zip(syms, results, strict=True)
                      if isinstance(r, AdsError)]
            if not errors:
                return [r for r in results if isinstance(r, bytes)]
            sym, err = errors[0]
            if attempt or err.code not in (ERR_SYMBOL_VERSION_INVALID, ERR_SYMBOL_NOT_FOUND):
                raise ads_error(err.code, f"sum-read item {sym.name!r}", symbol=sym.name)
            await self._reacquire(f"0x{err.code:x} in a sum-read")
        raise AssertionError("unreachable")

    async def subscribe(self, sym: Symbol, mode: TransmissionMode, cycle_s: float,
                        callback: NotificationCallback, max_delay_s: float = 0.0) -> Subscription:
        """A notification on ``sym`` that survives reconnects and online changes."""
        sub = Subscription(sym, mode, cycle_s, max_delay_s, callback)
        self._subs.append(sub)
        if self._conn is not None and self.state == LinkState.CONNECTED:
            if sym.handle is None:
                await self._acquire(sym, raise_on_error=False)
            await self._arm(sub)
        return sub

    async def unsubscribe(self, sub: Subscription) -> None:
        """Stop a subscription and delete its notification on the PLC."""
        if sub in self._subs:
            self._subs.remove(sub)
        h, sub.server_handle = sub.server_handle, None
        if h is not None:
            self._notes.pop(h, None)
            if self._conn is not None:
                await self.delete_notification(h)
