"""AMS/TCP framing and the 32-byte AMS header, all little-endian.

A frame on the wire is a 6-byte AMS/TCP header (u16 reserved = 0, u32 length of what
follows), the AMS header, then ``data_length`` bytes of ADS payload. AMS/TCP has no sync
marker, so after garbage :class:`AmsStreamDecoder` resynchronises by scanning for the next
*plausible* header (reserved 0, a known command, request or response flags, and a data
length that agrees with the TCP length): good frames after bad bytes still decode.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from enum import IntEnum

AMS_TCP_PORT = 48898
"""The TCP port of the TwinCAT AMS router."""

TCP_HEADER = struct.Struct("<HI")
AMS_HEADER = struct.Struct("<6sH6sHHHIII")
TCP_HEADER_BYTES = TCP_HEADER.size  # 6
AMS_HEADER_BYTES = AMS_HEADER.size  # 32
# Far above any frame fcpd exchanges (a sum-read of 500 LREALs is ~6 KiB) yet small enough
# that a corrupt length cannot make the decoder buffer megabytes before giving up on it.
MAX_DATA_BYTES = 1 << 20

STATE_REQUEST = 0x0004
"""State flags of a request (the ADS-command bit)."""
STATE_RESPONSE = 0x0005
"""State flags of a response (ADS-command bit | response bit)."""
RESPONSE_FLAG = 0x0001


class Command(IntEnum):
    """ADS command ids."""

    READ_DEVICE_INFO = 1
    READ = 2
    WRITE = 3
    READ_STATE = 4
    WRITE_CONTROL = 5
    ADD_NOTIFICATION = 6
    DELETE_NOTIFICATION = 7
    NOTIFICATION = 8
    READ_WRITE = 9


class IndexGroup(IntEnum):
    """The reserved index groups fcpd uses."""

    SYM_HANDLE_BY_NAME = 0xF003
    SYM_VALUE_BY_NAME = 0xF004
    SYM_VALUE_BY_HANDLE = 0xF005
    SYM_RELEASE_HANDLE = 0xF006
    SYM_VERSION = 0xF008
    SYM_INFO_BY_NAME_EX = 0xF009
    SUM_READ = 0xF080
    SUM_WRITE = 0xF081
    SUM_READ_WRITE = 0xF082


class AdsState(IntEnum):
    """The ADS state a device reports in ReadState."""

    INVALID = 0
    IDLE = 1
    RESET = 2
    INIT = 3
    START = 4
    RUN = 5
    STOP = 6
    SAVECFG = 7
    LOADCFG = 8
    POWERFAILURE = 9
    POWERGOOD = 10
    ERROR = 11
    SHUTDOWN = 12
    SUSPEND = 13
    RESUME = 14
    CONFIG = 15
    RECONFIG = 16


_KNOWN_COMMANDS = frozenset(int(c) for c in Command)


class AmsDecodeError(ValueError):
    """Bytes that are not a valid AMS frame or ADS payload."""


_NET_ID_RE = re.compile(r"^\d{1,3}(\.\d{1,3}){5}$")


@dataclass(frozen=True, slots=True)
class NetId:
    """An AMS NetId: six octets, written ``a.b.c.d.e.f``."""

    octets: tuple[int, int, int, int, int, int]

    @classmethod
    def parse(cls, text: str) -> NetId:
        """Parse ``"5.6.7.8.1.1"``; raises ValueError saying what is wrong."""
        if not _NET_ID_RE.match(text.strip()):
            raise ValueError(f"AMS NetId must be six numbers 0-255 joined by dots, got {text!r}")
        parts = tuple(int(p) for p in text.strip().split("."))
        if any(p > 255 for p in parts):
            raise ValueError(f"AMS NetId octets must be 0-255, got {text!r}")
        return cls(parts)  # type: ignore[arg-type]

    @classmethod
    def from_bytes(cls, raw: bytes) -> NetId:
        if len(raw) != 6:
            raise AmsDecodeError(f"an AMS NetId is 6 bytes, got {len(raw)}")
        return cls(tuple(raw))  # type: ignore[arg-type]

    def to_bytes(self) -> bytes:
        return bytes(self.octets)

    def __str__(self) -> str:
        return ".".join(str(o) for o in self.octets)


@dataclass(frozen=True, slots=True)
class AmsAddress:
    """A NetId and an AMS port (851 = the first TwinCAT 3 PLC runtime)."""

    net_id: NetId
    port: int

    def __str__(self) -> str:
        return f"{self.net_id}:{self.port}"


@dataclass(frozen=True, slots=True)
class AmsHeader:
    """The 32-byte AMS header."""

    target: AmsAddress
    source: AmsAddress
    command: int
    state_flags: int
    data_length: int
    error_code: int
    invoke_id: int

    @property
    def is_response(self) -> bool:
        return bool(self.state_flags & RESPONSE_FLAG)

    def encode(self) -> bytes:
        return AMS_HEADER.pack(
            self.target.net_id.to_bytes(), self.target.port,
            self.source.net_id.to_bytes(), self.source.port,
            self.command, self.state_flags, self.data_length, self.error_code,
            self.invoke_id,
        )

    @classmethod
    def decode(cls, raw: bytes) -> AmsHeader:
        """Decode exactly 32 bytes; raises :class:`AmsDecodeError` otherwise."""
        if len(raw) != AMS_HEADER_BYTES:
            raise AmsDecodeError(f"an AMS header is {AMS_HEADER_BYTES} bytes, got {len(raw)}")
        tnet, tport, snet, sport, cmd, flags, length, err, invoke = AMS_HEADER.unpack(raw)
        return cls(
            AmsAddress(NetId.from_bytes(tnet), tport), AmsAddress(NetId.from_bytes(snet), sport),
            cmd, flags, length, err, invoke,
        )


@dataclass(frozen=True, slots=True)
class AmsFrame:
    """One AMS packet: header and ADS payload."""

    header: AmsHeader
    data: bytes


def encode_frame(
    target: AmsAddress, source: AmsAddress, command: int, state_flags: int,
    invoke_id: int, data: bytes = b"", error_code: int = 0,
) -> bytes:
    """The full wire bytes (AMS/TCP header + AMS header + data) of one packet."""
    header = AmsHeader(target, source, command, state_flags, len(data), error_code, invoke_id)
    return TCP_HEADER.pack(0, AMS_HEADER_BYTES + len(data)) + header.encode() + data


def _plausible(buf: bytes | bytearray, pos: int) -> bool | None:
    """Whether a frame starts at ``pos``: True, False, or None when more bytes are needed."""
    avail = len(buf) - pos
    if avail < 2:
        return None
    if buf[pos] != 0 or buf[pos + 1] != 0:
        return False
    if avail < TCP_HEADER_BYTES:
        return None
    _, length = TCP_HEADER.unpack_from(buf, pos)
    if not AMS_HEADER_BYTES <= length <= AMS_HEADER_BYTES + MAX_DATA_BYTES:
        return False
    if avail < TCP_HEADER_BYTES + AMS_HEADER_BYTES:
        return None
    cmd, flags, data_length = struct.unpack_from("<HHI", buf, pos + TCP_HEADER_BYTES + 16)
    return (
        cmd in _KNOWN_COMMANDS
        and flags in (STATE_REQUEST, STATE_RESPONSE)
        and data_length == length - AMS_HEADER_BYTES
    )


def decode_frame(raw: bytes) -> AmsFrame:
    """Decode exactly one complete frame; raises :class:`AmsDecodeError` on anything else."""
    ok = _plausible(raw, 0)
    if ok is None:
        raise AmsDecodeError(f"truncated AMS frame ({len(raw)} bytes)")
    if not ok:
        raise AmsDecodeError("not an AMS frame (bad reserved field, length, command or flags)")
    _, length = TCP_HEADER.unpack_from(raw, 0)
    if len(raw) != TCP_HEADER_BYTES + length:
        raise AmsDecodeError(
            f"AMS/TCP length says {TCP_HEADER_BYTES + length} bytes, frame has {len(raw)}")
    start = TCP_HEADER_BYTES
    header = AmsHeader.decode(bytes(raw[start:start + AMS_HEADER_BYTES]))
    return AmsFrame(header, bytes(raw[start + AMS_HEADER_BYTES:]))


# Where a frame can start: its two reserved zero bytes, then a length that is not 0 (a
# run of zeros holds none).
_CANDIDATE = re.compile(rb"\x00\x00(?!\x00{4})")


class AmsStreamDecoder:
    """Cuts a TCP byte stream into AMS frames; never raises on bytes.

    ``bad_bytes`` counts bytes skipped while resynchronising and ``resyncs`` the number of
    times that happened; the buffer never holds more than one maximal frame.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.bad_bytes = 0
        self.resyncs = 0

    def feed(self, data: bytes) -> list[AmsFrame]:
        """Add received bytes; return every frame now complete, in order."""
        buf = self._buf
        buf += data
        frames: list[AmsFrame] = []
        pos = 0
        skipping = False
        while True:
            ok = _plausible(buf, pos)
            if ok is None:
                break
            if not ok:
                # Jump to the next place a frame could start (or keep the last byte, which
                # may start one). Stepping byte by byte in Python held the event loop
                # 50-100 ms per 256 KiB of garbage.
                found = _CANDIDATE.search(buf, pos + 1)
                nxt = found.start() if found else max(pos + 1, len(buf) - 1)
                self.bad_bytes += nxt - pos
                pos = nxt
                if not skipping:
                    skipping = True
                    self.resyncs += 1
                continue
            skipping = False
            _, length = TCP_HEADER.unpack_from(buf, pos)
            end = pos + TCP_HEADER_BYTES + length
            if end > len(buf):
                break
            hstart = pos + TCP_HEADER_BYTES
            header = AmsHeader.decode(bytes(buf[hstart:hstart + AMS_HEADER_BYTES]))
            frames.append(AmsFrame(header, bytes(buf[hstart + AMS_HEADER_BYTES:end])))
            pos = end
        del buf[:pos]
        return frames

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a frame."""
        return len(self._buf)
