"""The payloads fcpd's links carry inside :mod:`fcpd.drivers.framing` frames.

All multi-byte fields are little-endian (every common MCU's native order); docs/protocols.md
lists them byte by byte. A frame whose CRC is right but whose payload has the wrong size for
its type is malformed: parsers return None and the caller counts it as a bad frame.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag

from fcpd.drivers.framing import OVERHEAD_N, encode_frame


class MsgType(IntEnum):
    """Frame TYPE byte values."""

    SENSOR_SAMPLE = 0x01  # sensor → PC
    FEED = 0x10  # PC → stepper agent
    HEARTBEAT = 0x11  # PC → stepper agent
    STATUS = 0x20  # stepper agent → PC (an ack, or unsolicited on a state change)


# -- force sensor ----------------------------------------------------------------------
_SAMPLE = struct.Struct("<IIf")  # sample counter, sensor time in µs, value


@dataclass(frozen=True, slots=True)
class SensorSample:
    """A sensor sample as sent: the sensor's own counter and clock, the raw value."""

    counter: int  # u32, +1 per conversion, wrapping
    t_us: int  # u32, the sensor's clock in microseconds, wrapping
    value: float  # f32; force_n = value * scale + offset (config)


def encode_sensor_sample(seq: int, s: SensorSample) -> bytes:
    payload = _SAMPLE.pack(s.counter & 0xFFFFFFFF, s.t_us & 0xFFFFFFFF, s.value)
    return encode_frame(MsgType.SENSOR_SAMPLE, seq, payload)


def parse_sensor_sample(payload: bytes) -> SensorSample | None:
    if len(payload) != _SAMPLE.size:
        return None
    counter, t_us, value = _SAMPLE.unpack(payload)
    if not math.isfinite(value):
        return None
    return SensorSample(counter, t_us, value)


# -- stepper link ----------------------------------------------------------------------
class FeedFlags(IntFlag):
    ENABLE = 0x01  # the motor may run at the commanded rate
    RESET = 0x02  # clear latched faults (sent once, by an explicit re-arm on the PC)


_FEED = struct.Struct("<fHBx")  # rate steps/s, dead-man ms, flags, reserved
_HEARTBEAT = struct.Struct("<I")  # PC monotonic time, ms, wrapping


@dataclass(frozen=True, slots=True)
class FeedCommand:
    rate_steps_s: float  # signed: negative retracts
    deadman_ms: int  # the agent stops the motor if no valid FEED arrives within this
    flags: FeedFlags


def encode_feed(seq: int, cmd: FeedCommand) -> bytes:
    payload = _FEED.pack(cmd.rate_steps_s, cmd.deadman_ms, int(cmd.flags))
    return encode_frame(MsgType.FEED, seq, payload)


def parse_feed(payload: bytes) -> FeedCommand | None:
    if len(payload) != _FEED.size:
        return None
    rate, deadman_ms, flags = _FEED.unpack(payload)
    return FeedCommand(rate, deadman_ms, FeedFlags(flags & 0x03))


def encode_heartbeat(seq: int, host_ms: int) -> bytes:
    return encode_frame(MsgType.HEARTBEAT, seq, _HEARTBEAT.pack(host_ms & 0xFFFFFFFF))


def parse_heartbeat(payload: bytes) -> int | None:
    if len(payload) != _HEARTBEAT.size:
        return None
    (host_ms,) = _HEARTBEAT.unpack(payload)
    return int(host_ms)


class AgentState(IntEnum):
    STOPPED = 0  # not enabled; motor at rest
    RUNNING = 1  # enabled, following FEED commands
    FAULT = 2  # a latched fault stopped the motor; needs a FEED with RESET


class AgentFault(IntFlag):
    NONE = 0
    DEADMAN = 0x0001  # no valid FEED within the dead-man time while enabled (latched)
    LINK_LOST = 0x0002  # the PC's link dropped while enabled (latched)
    BACKEND = 0x0004  # the step generator reported an error (latched)
    BAD_COMMAND = 0x0008  # a FEED with a non-finite rate or a zero dead-man (latched)
    RATE_LIMITED = 0x0100  # informational: the last command exceeded max rate, clamped

    def describe(self) -> str:
        """The faults by name, for people: ``"DEADMAN|RATE_LIMITED"``, ``"none"``; a bit
        this version does not know is shown in hex. (``str()`` of an IntFlag is its number,
        and "agent fault 1" told an operator nothing.)"""
        names = [f.name for f in AgentFault if f and f in self and f.name]
        unknown = int(self) & ~sum(int(f) for f in AgentFault)
        if unknown:
            names.append(f"0x{unknown:04x}")
        return "|".join(names) or "none"


LATCHED_FAULTS = AgentFault.DEADMAN | AgentFault.LINK_LOST | AgentFault.BACKEND | (
    AgentFault.BAD_COMMAND)

# ack seq, ack type, state, reserved, faults, dead-man ms in force, target and actual
# rate (steps/s), position (steps), agent uptime (ms)
_STATUS = struct.Struct("<BBBxHHffiI")
# Whole frames on the wire, for what a serial line's baud rate must carry.
SENSOR_FRAME_BYTES = OVERHEAD_N + _SAMPLE.size
STATUS_FRAME_BYTES = OVERHEAD_N + _STATUS.size


@dataclass(frozen=True, slots=True)
class AgentStatus:
    ack_seq: int  # SEQ of the frame acknowledged (with ack_type 0: the last one received)
    ack_type: int  # TYPE of the frame acknowledged; 0: unsolicited (a state change)
    state: AgentState
    faults: AgentFault
    deadman_ms: int
    target_steps_s: float  # after the agent's limits
    actual_steps_s: float  # what the step generator runs now (ramped)
    position_steps: int  # i32, wrapping
    uptime_ms: int  # u32, the agent's monotonic clock


def encode_status(seq: int, st: AgentStatus) -> bytes:
    payload = _STATUS.pack(
        st.ack_seq & 0xFF, st.ack_type & 0xFF, int(st.state), int(st.faults) & 0xFFFF,
        st.deadman_ms & 0xFFFF, st.target_steps_s, st.actual_steps_s,
        _wrap_i32(st.position_steps), st.uptime_ms & 0xFFFFFFFF,
    )
    return encode_frame(MsgType.STATUS, seq, payload)


def parse_status(payload: bytes) -> AgentStatus | None:
    if len(payload) != _STATUS.size:
        return None
    ack_seq, ack_type, state, faults, deadman_ms, target, actual, pos, up = _STATUS.unpack(
        payload)
    if state not in AgentState._value2member_map_:
        return None
    return AgentStatus(ack_seq, ack_type, AgentState(state), AgentFault(faults), deadman_ms,
                       target, actual, pos, up)


def _wrap_i32(v: int) -> int:
    return (v + 2**31) % 2**32 - 2**31
