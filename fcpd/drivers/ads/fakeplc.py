"""A fake TwinCAT PLC: an asyncio AMS/TCP server for tests and the emulated printer.

It serves a symbol table (in a memory area at index group 0x4040, like the PLC's %M area)
by name, by handle and by address; sum-read and sum-write; ReadState and ReadDeviceInfo;
device notifications, cyclic and on change (several samples of one instant go out in one
stamp); symbol info (0xF009) for AdsLib. Faults on demand: :meth:`FakePlc.bump_symbol_version`
(an online change: old handles answer 0x711 and their notifications stop),
:meth:`FakePlc.restart` (connections dropped, handles and notifications gone),
:meth:`FakePlc.reset_connections` (TCP reset), ``silent`` (no answers at all, like a PLC that
hangs behind a half-open connection), :meth:`FakePlc.inject` (raw bytes to every client) and
``allowed_net_ids`` (requests from other NetIds are ignored, as a PLC without a route does).

:meth:`FakePlc.serve_motion` keeps motion symbols up to date from a callable, for example
:func:`tower_motion_source` over :class:`fcpd.hal.sim.motion.TowerMotion` on the wall clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import structlog

from fcpd.drivers.ads import commands as cmd
from fcpd.drivers.ads.ams import (
    STATE_REQUEST,
    STATE_RESPONSE,
    AdsState,
    AmsAddress,
    AmsDecodeError,
    AmsFrame,
    AmsStreamDecoder,
    Command,
    IndexGroup,
    NetId,
    encode_frame,
)
from fcpd.drivers.ads.errors import (
    ERR_INVALID_INDEX_GROUP,
    ERR_INVALID_INDEX_OFFSET,
    ERR_INVALID_SIZE,
    ERR_NOTIFICATION_HANDLE_INVALID,
    ERR_SERVICE_NOT_SUPPORTED,
    ERR_SYMBOL_NOT_FOUND,
    ERR_SYMBOL_VERSION_INVALID,
    ERR_TARGET_MACHINE_NOT_FOUND,
    ERR_TARGET_PORT_NOT_FOUND,
)
from fcpd.drivers.ads.notification import (
    NotificationSample,
    NotificationStamp,
    TransmissionMode,
    encode_notification_stream,
    unix_s_to_filetime,
)
from fcpd.drivers.ads.plctypes import (
    ADS_TYPE_CODE,
    ADST_BIGTYPE,
    StructLayout,
    Value,
    decode_value,
    encode_value,
    type_size,
)
from fcpd.hal.clock import Clock, MonotonicClock
from fcpd.hal.sim.motion import TowerMotion

log = structlog.get_logger("fcpd.fakeplc")

MEMORY_GROUP = 0x4040
"""Index group of the fake PLC's memory area (TwinCAT's %M area)."""
_U32 = struct.Struct("<I")
_MIN_CYCLE_S = 0.001


class _AdsFailError(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


@dataclass
class FakeSymbol:
    """A variable of the fake PLC, stored at ``index_offset`` in the memory area."""

    name: str
    type_name: str
    size: int
    index_offset: int
    data_type: int
    plc_type: str | None  # elementary type, None for structs
    comment: str = ""

    @property
    def index_group(self) -> int:
        return MEMORY_GROUP


@dataclass
class _Handle:
    symbol: FakeSymbol
    version: int


@dataclass
class _Note:
    conn: _ServerConn
    client: AmsAddress
    index_group: int
    index_offset: int
    length: int
    mode: int
    cycle_s: float
    task: asyncio.Task[None] | None = None
    last: bytes | None = None


@dataclass
class FakePlcCounters:
    """What the fake PLC saw (tests check these)."""

    connections: int = 0
    requests: int = 0
    ignored: int = 0
    bad_requests: int = 0
    bad_bytes: int = 0
    notifications_sent: int = 0
    by_command: dict[int, int] = field(default_factory=dict)


class _ServerConn(asyncio.Protocol):
    def __init__(self, plc: FakePlc) -> None:
        self.plc = plc
        self.decoder = AmsStreamDecoder()
        self.transport: asyncio.Transport | None = None
        self._pending_changes: list[_Note] = []

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.plc._conns.add(self)
        self.plc.counters.connections += 1

    def connection_lost(self, exc: Exception | None) -> None:
        self.plc._conns.discard(self)
        self.plc._drop_notes(self)

    def data_received(self, data: bytes) -> None:
        bad0 = self.decoder.bad_bytes
        frames = self.decoder.feed(data)
        self.plc.counters.bad_bytes += self.decoder.bad_bytes - bad0
        for frame in frames:
            self.plc._on_request(self, frame)

    def send(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(data)

    def queue_change(self, note: _Note) -> None:
        """Collect on-change samples of this loop iteration into one notification frame."""
        if not self._pending_changes:
            asyncio.get_running_loop().call_soon(self._flush_changes)
        if note not in self._pending_changes:
            self._pending_changes.append(note)

    def _flush_changes(self) -> None:
        notes, self._pending_changes = self._pending_changes, []
        self.plc._send_samples(self, notes, only_changed=True)


class FakePlc:
    """An AMS/TCP server that behaves like a TwinCAT 3 PLC runtime, on 127.0.0.1."""

    def __init__(
        self, *, net_id: str = "127.0.0.1.1.1", ams_port: int = 851,
        host: str = "127.0.0.1", port: int = 0,
        device: cmd.DeviceInfo | None = None,
        allowed_net_ids: Iterable[str] | None = None,
    ) -> None:
        self.address = AmsAddress(NetId.parse(net_id), ams_port)
        self.host = host
        self.port = port
        self.device = device or cmd.DeviceInfo(3, 1, 4024, "fcpd fake PLC")
        self.allowed_net_ids = (None if allowed_net_ids is None
                                else {NetId.parse(n) for n in allowed_net_ids})
        self.ads_state = int(AdsState.RUN)
        self.symbol_version = 1
        self.silent = False
        self.counters = FakePlcCounters()
        self.memory = bytearray()
        self.symbols: dict[str, FakeSymbol] = {}
        self._handles: dict[int, _Handle] = {}
        self._next_handle = 0x100
        self._notes: dict[int, _Note] = {}
        self._next_note = 1
        self._conns: set[_ServerConn] = set()
        self._server: asyncio.Server | None = None
        self._motion_task: asyncio.Task[None] | None = None

    # -- symbols ---------------------------------------------------------------------------
    def add_symbol(self, name: str, plc_type: str, value: Value = 0,
                   comment: str = "") -> FakeSymbol:
        """Declare an elementary variable, e.g. ``add_symbol("MAIN.bPrinting", "BOOL")``."""
        sym = self._declare(name, plc_type, type_size(plc_type), ADS_TYPE_CODE[plc_type],
                            plc_type, comment)
        self._store(sym, encode_value(plc_type, value))
        return sym

    def add_struct(self, name: str, layout: StructLayout, type_name: str = "ST_FcpdMotion",
                   values: Mapping[str, Value] | None = None) -> FakeSymbol:
        """Declare a packed struct variable (``pack_mode`` 1) of ``layout``."""
        sym = self._declare(name, type_name, layout.size, ADST_BIGTYPE, None, "")
        self._store(sym, layout.encode(values or {}))
        return sym

    def _declare(self, name: str, type_name: str, size: int, data_type: int,
                 plc_type: str | None, comment: str) -> FakeSymbol:
        key = name.lower()
        if key in self.symbols:
            raise ValueError(f"symbol {name!r} already declared")
        sym = FakeSymbol(name, type_name, size, len(self.memory), data_type, plc_type, comment)
        self.memory.extend(bytes(size))
        self.symbols[key] = sym
        return sym

    def _symbol(self, name: str) -> FakeSymbol:
        sym = self.symbols.get(name.rstrip("\0").lower())  # TwinCAT names ignore case
        if sym is None:
            raise _AdsFailError(ERR_SYMBOL_NOT_FOUND)
        return sym

    def set_raw(self, name: str, raw: bytes) -> None:
        """Write a symbol's bytes (as the PLC program would); fires on-change notifications."""
        sym = self._symbol(name)
        if len(raw) != sym.size:
            raise ValueError(f"{name!r} is {sym.size} bytes, got {len(raw)}")
        self._store(sym, raw)

    def set(self, name: str, value: Value) -> None:
        """Write an elementary symbol's value."""
        sym = self._symbol(name)
        assert sym.plc_type is not None, f"{name!r} is a struct: use set_raw"
        self._store(sym, encode_value(sym.plc_type, value))

    def get_raw(self, name: str) -> bytes:
        sym = self._symbol(name)
        return bytes(self.memory[sym.index_offset:sym.index_offset + sym.size])

    def get(self, name: str) -> Value:
        sym = self._symbol(name)
        assert sym.plc_type is not None, f"{name!r} is a struct: use get_raw"
        return decode_value(sym.plc_type, self.get_raw(name))

    def _store(self, sym: FakeSymbol, raw: bytes) -> None:
        self._write_memory(sym.index_offset, raw)

    def _write_memory(self, offset: int, raw: bytes) -> None:
        end = offset + len(raw)
        if self.memory[offset:end] == raw:
            return
        self.memory[offset:end] = raw
        for note in list(self._notes.values()):
            if note.mode != TransmissionMode.ON_CHANGE:
                continue
            lo, hi = self._note_span(note)
            if lo < end and offset < hi:
                note.conn.queue_change(note)

    # -- lifecycle and faults --------------------------------------------------------------
    async def start(self) -> int:
        """Listen; returns the TCP port (an ephemeral one unless ``port`` was given)."""
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(
            lambda: _ServerConn(self), self.host, self.port, reuse_address=True)
        self.port = int(self._server.sockets[0].getsockname()[1])
        log.info("fake PLC listening", host=self.host, port=self.port,
                 net_id=str(self.address.net_id))
        return self.port

    async def stop(self) -> None:
        """Stop serving: close the listener and every connection."""
        if self._motion_task is not None:
            self._motion_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._motion_task
            self._motion_task = None
        await self._close_all()

    async def _close_all(self) -> None:
        if self._server is not None:
            self._server.close()
        self.reset_connections()
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    async def restart(self, downtime_s: float = 0.0) -> None:
        """Like a PLC restart: drop every client, forget handles and notifications, and
        listen again on the same port after ``downtime_s``."""
        await self._close_all()
        self._handles.clear()
        for note in list(self._notes.values()):
            self._cancel_note(note)
        self._notes.clear()
        if downtime_s > 0:
            await asyncio.sleep(downtime_s)
        await self.start()

    def reset_connections(self) -> None:
        """Abort every client connection (the client sees a TCP reset)."""
        for conn in list(self._conns):
            if conn.transport is not None:
                conn.transport.abort()

    def bump_symbol_version(self) -> None:
        """Simulate an online change: old handles become invalid (0x711), and notifications
        registered through them stop."""
        self.symbol_version = (self.symbol_version + 1) & 0xFF
        for h, note in list(self._notes.items()):
            if note.index_group == IndexGroup.SYM_VALUE_BY_HANDLE:
                self._cancel_note(note)
                del self._notes[h]
        for note in self._notes.values():
            if (note.index_group == IndexGroup.SYM_VERSION
                    and note.mode == TransmissionMode.ON_CHANGE):
                note.conn.queue_change(note)

    def inject(self, raw: bytes) -> None:
        """Send raw bytes to every connected client (garbage, forged frames)."""
        for conn in list(self._conns):
            conn.send(raw)

    def notification_frame(self, client: AmsAddress, stamps: list[NotificationStamp]) -> bytes:
        """A DeviceNotification frame as this PLC would send it to ``client``."""
        return encode_frame(client, self.address, Command.NOTIFICATION, STATE_REQUEST, 0,
                            encode_notification_stream(stamps))

    @property
    def clients(self) -> list[AmsAddress]:
        """AMS addresses of clients that registered notifications."""
        return sorted({n.client for n in self._notes.values()}, key=str)

    # -- requests --------------------------------------------------------------------------
    def _on_request(self, conn: _ServerConn, frame: AmsFrame) -> None:
        h = frame.header
        if h.is_response:
            self.counters.ignored += 1
            return
        if self.silent or (self.allowed_net_ids is not None
                           and h.source.net_id not in self.allowed_net_ids):
            self.counters.ignored += 1
            return
        self.counters.requests += 1
        self.counters.by_command[h.command] = self.counters.by_command.get(h.command, 0) + 1
        header_error = 0
        payload = b""
        after: Callable[[], None] | None = None
        if h.target.net_id != self.address.net_id:
            header_error = ERR_TARGET_MACHINE_NOT_FOUND
        elif h.target.port != self.address.port:
            header_error = ERR_TARGET_PORT_NOT_FOUND
        else:
            try:
                payload, after = self._dispatch(conn, frame)
            except _AdsFailError as exc:
                payload = self._error_response(h.command, exc.code)
            except AmsDecodeError:
                self.counters.bad_requests += 1
                payload = self._error_response(h.command, ERR_INVALID_SIZE)
        conn.send(encode_frame(h.source, self.address, h.command, STATE_RESPONSE,
                               h.invoke_id, payload, error_code=header_error))
        if after is not None:
            after()

    @staticmethod
    def _error_response(command: int, code: int) -> bytes:
        """An error answer with the fields of a success answer zeroed: AdsLib reads the
        length (Read, ReadWrite) or handle (AddDeviceNotification) even on an error."""
        if command in (Command.READ, Command.READ_WRITE, Command.ADD_NOTIFICATION):
            return cmd.result_response(code, _U32.pack(0))
        return cmd.result_response(code)

    def _dispatch(self, conn: _ServerConn, frame: AmsFrame  # noqa: PLR0911 - one per command
                  ) -> tuple[bytes, Callable[[], None] | None]:
        c, data = frame.header.command, frame.data
        if c == Command.READ_DEVICE_INFO:
            return cmd.device_info_response(self.device), None
        if c == Command.READ_STATE:
            return cmd.read_state_response(cmd.DeviceState(self.ads_state, 0)), None
        if c == Command.READ:
            ig, io, length = cmd.decode_read_request(data)
            return cmd.read_response(self._read(ig, io, length)), None
        if c == Command.WRITE:
            ig, io, value = cmd.decode_write_request(data)
            self._write(ig, io, value)
            return cmd.result_response(), None
        if c == Command.READ_WRITE:
            ig, io, rlen, value = cmd.decode_read_write_request(data)
            return cmd.read_response(self._read_write(ig, io, rlen, value)), None
        if c == Command.WRITE_CONTROL:
            if len(data) >= 2:
                self.ads_state = struct.unpack_from("<H", data, 0)[0]
            return cmd.result_response(), None
        if c == Command.ADD_NOTIFICATION:
            return self._add_note(conn, frame)
        if c == Command.DELETE_NOTIFICATION:
            handle = cmd.decode_u32(data, "DeleteDeviceNotification request")
            note = self._notes.pop(handle, None)
            if note is None:
                raise _AdsFailError(ERR_NOTIFICATION_HANDLE_INVALID)
            self._cancel_note(note)
            return cmd.result_response(), None
        raise _AdsFailError(ERR_SERVICE_NOT_SUPPORTED)

    def _by_handle(self, handle: int) -> FakeSymbol:
        h = self._handles.get(handle)
        if h is None:
            raise _AdsFailError(ERR_SYMBOL_NOT_FOUND)
        if h.version != self.symbol_version:
            raise _AdsFailError(ERR_SYMBOL_VERSION_INVALID)
        return h.symbol

    def _span(self, ig: int, io: int, length: int) -> tuple[int, int]:
        """The memory span (start, end) that (ig, io, length) reads; raises ADS errors."""
        if ig == IndexGroup.SYM_VALUE_BY_HANDLE:
            sym = self._by_handle(io)
            if length > sym.size:
                raise _AdsFailError(ERR_INVALID_SIZE)
            return sym.index_offset, sym.index_offset + length
        if ig == MEMORY_GROUP:
            if io + length > len(self.memory):
                raise _AdsFailError(ERR_INVALID_INDEX_OFFSET)
            return io, io + length
        raise _AdsFailError(ERR_INVALID_INDEX_GROUP)

    def _read(self, ig: int, io: int, length: int) -> bytes:
        if ig == IndexGroup.SYM_VERSION:
            return bytes([self.symbol_version])[:length]
        lo, hi = self._span(ig, io, length)
        return bytes(self.memory[lo:hi])

    def _write(self, ig: int, io: int, value: bytes) -> None:
        if ig == IndexGroup.SYM_RELEASE_HANDLE:
            if len(value) < 4 or self._handles.pop(_U32.unpack_from(value, 0)[0], None) is None:
                raise _AdsFailError(ERR_SYMBOL_NOT_FOUND)
            return
        lo, _ = self._span(ig, io, len(value))
        self._write_memory(lo, value)

    def _read_write(self, ig: int, io: int, rlen: int, value: bytes) -> bytes:
        if ig == IndexGroup.SYM_HANDLE_BY_NAME:
            sym = self._symbol(value.decode("latin-1"))
            handle = self._next_handle
            self._next_handle += 1
            self._handles[handle] = _Handle(sym, self.symbol_version)
            return _U32.pack(handle)
        if ig == IndexGroup.SYM_VALUE_BY_NAME:
            sym = self._symbol(value.decode("latin-1"))
            return bytes(self.memory[sym.index_offset:sym.index_offset + min(rlen, sym.size)])
        if ig == IndexGroup.SYM_INFO_BY_NAME_EX:
            sym = self._symbol(value.decode("latin-1"))
            entry = cmd.encode_symbol_info(cmd.SymbolInfo(
                sym.index_group, sym.index_offset, sym.size, sym.data_type, 0x8,
                sym.name, sym.type_name, sym.comment))
            return entry[:rlen]
        if ig == IndexGroup.SUM_READ:
            items = cmd.decode_sum_items(io, value)
            codes: list[int] = []
            body = bytearray()
            for item in items:
                try:
                    part = self._read(item.index_group, item.index_offset, item.length)
                    codes.append(0)
                except _AdsFailError as exc:
                    part = b""
                    codes.append(exc.code)
                body += part.ljust(item.length, b"\0")
            return struct.pack(f"<{len(codes)}I", *codes) + bytes(body)
        if ig == IndexGroup.SUM_WRITE:
            items = cmd.decode_sum_items(io, value)
            pos = 12 * io
            codes = []
            for item in items:
                chunk = value[pos:pos + item.length]
                pos += item.length
                try:
                    self._write(item.index_group, item.index_offset, chunk)
                    codes.append(0)
                except _AdsFailError as exc:
                    codes.append(exc.code)
            return struct.pack(f"<{len(codes)}I", *codes)
        raise _AdsFailError(ERR_INVALID_INDEX_GROUP)

    # -- notifications ---------------------------------------------------------------------
    def _note_span(self, note: _Note) -> tuple[int, int]:
        try:
            return self._span(note.index_group, note.index_offset, note.length)
        except _AdsFailError:
            return (0, 0)

    def _add_note(self, conn: _ServerConn, frame: AmsFrame
                  ) -> tuple[bytes, Callable[[], None] | None]:
        ig, io, length, mode, _delay, cycle = cmd.decode_add_notification_request(frame.data)
        if mode not in (TransmissionMode.CYCLIC, TransmissionMode.ON_CHANGE):
            raise _AdsFailError(0x713)
        self._read(ig, io, length)  # the address must be readable now
        handle = self._next_note
        self._next_note += 1
        note = _Note(conn, frame.header.source, ig, io, length, mode,
                     max(_MIN_CYCLE_S, cycle / 1e7))
        self._notes[handle] = note
        if mode == TransmissionMode.CYCLIC:
            note.task = asyncio.get_running_loop().create_task(self._cyclic(handle, note))
            return cmd.result_response(0, _U32.pack(handle)), None
        # TwinCAT sends an on-change notification's current value at its next check, one
        # cycle later; sooner would race AdsLib, which maps the handle only after the answer.
        loop = asyncio.get_running_loop()

        def first_sample() -> None:
            loop.call_later(note.cycle_s, conn.queue_change, note)

        return cmd.result_response(0, _U32.pack(handle)), first_sample

    def _cancel_note(self, note: _Note) -> None:
        if note.task is not None:
            note.task.cancel()
            note.task = None

    def _drop_notes(self, conn: _ServerConn) -> None:
        for h, note in list(self._notes.items()):
            if note.conn is conn:
                self._cancel_note(note)
                del self._notes[h]

    async def _cyclic(self, handle: int, note: _Note) -> None:
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while self._notes.get(handle) is note:
            self._send_samples(note.conn, [note], only_changed=False)
            next_t += note.cycle_s
            delay = next_t - loop.time()
            if delay < 0:
                next_t = loop.time()
                delay = 0
            await asyncio.sleep(delay)

    def _send_samples(self, conn: _ServerConn, notes: list[_Note], *,
                      only_changed: bool) -> None:
        if self.silent or not notes:
            return
        by_client: dict[AmsAddress, list[NotificationSample]] = {}
        handle_of = {id(n): h for h, n in self._notes.items()}
        for note in notes:
            h = handle_of.get(id(note))
            if h is None:
                continue
            try:
                value = self._read(note.index_group, note.index_offset, note.length)
            except _AdsFailError:
                continue
            if only_changed and value == note.last:
                continue
            note.last = value
            by_client.setdefault(note.client, []).append(NotificationSample(h, value))
        stamp_ft = unix_s_to_filetime(time.time())
        for client, samples in by_client.items():
            conn.send(self.notification_frame(client, [NotificationStamp(stamp_ft,
                                                                         tuple(samples))]))
            self.counters.notifications_sent += len(samples)

    # -- motion ----------------------------------------------------------------------------
    def serve_motion(self, source: Callable[[], Mapping[str, Value]], period_s: float,
                     writers: Mapping[str, Callable[[Mapping[str, Value]], None]]) -> None:
        """Every ``period_s`` call ``source()`` and hand its values to each writer."""
        async def run() -> None:
            loop = asyncio.get_running_loop()
            next_t = loop.time()
            while True:
                values = source()
                for writer in writers.values():
                    writer(values)
                next_t += period_s
                await asyncio.sleep(max(0.0, next_t - loop.time()))

        if self._motion_task is not None:
            self._motion_task.cancel()
        self._motion_task = asyncio.get_running_loop().create_task(run(), name="fakeplc-motion")


# The individual variables the fake PLC declares next to the struct, for configs that read
# one symbol per field.
MOTION_SYMBOLS: dict[str, tuple[str, str]] = {
    "printing": ("MAIN.bPrinting", "BOOL"),
    "head_speed_mm_s": ("MAIN.fHeadSpeed", "LREAL"),
    "x_mm": ("MAIN.fPosX", "LREAL"),
    "y_mm": ("MAIN.fPosY", "LREAL"),
    "layer": ("MAIN.nLayer", "DINT"),
    "gcode_line": ("MAIN.nGcodeLine", "DINT"),
}
FAULT_SYMBOL = "MAIN.bFcpdFault"


def install_motion_symbols(plc: FakePlc, layout: StructLayout,
                           struct_symbol: str = "GVL_Fcpd.stMotion"
                           ) -> dict[str, Callable[[Mapping[str, Value]], None]]:
    """Declare the motion struct, the per-field symbols and the fault flag; returns the
    writers :meth:`FakePlc.serve_motion` takes."""
    plc.add_struct(struct_symbol, layout)
    for name, t in MOTION_SYMBOLS.values():
        plc.add_symbol(name, t)
    plc.add_symbol(FAULT_SYMBOL, "BOOL")

    def write_struct(values: Mapping[str, Value]) -> None:
        plc.set_raw(struct_symbol, layout.encode(values))

    def write_fields(values: Mapping[str, Value]) -> None:
        for key, (name, _t) in MOTION_SYMBOLS.items():
            if key in values:
                plc.set(name, values[key])

    return {"struct": write_struct, "symbols": write_fields}


def tower_motion_source(motion: TowerMotion, clock: Clock | None = None,
                        t0_s: float | None = None) -> Callable[[], dict[str, Value]]:
    """Motion values of a :class:`~fcpd.hal.sim.motion.TowerMotion` at ``clock`` time since
    ``t0_s`` (now, by default): the tower printed on the wall clock."""
    clk = clock or MonotonicClock()
    start_s = clk.now_s() if t0_s is None else t0_s

    def values() -> dict[str, Value]:
        t = clk.now_s() - start_s
        x, y, layer = motion.position_at(t)
        return {
            "printing": True, "head_speed_mm_s": motion.speed_at(t), "x_mm": x, "y_mm": y,
            "layer": layer, "gcode_line": 1 + 4 * layer,
        }

    return values
