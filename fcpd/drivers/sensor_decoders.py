"""Byte stream → raw sensor samples, for fcpd's binary frame and for ASCII lines.

Both decoders keep bounded buffers, never raise on input, and count what they skip in a
:class:`~fcpd.drivers.framing.DecoderCounters` (bad frames or lines, resyncs, discarded
bytes, bad ones in a row).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from fcpd.drivers.config import AsciiFormatConfig
from fcpd.drivers.framing import DecoderCounters, Frame, FrameDecoder
from fcpd.drivers.messages import MsgType, parse_sensor_sample

# A field is a plain decimal number (padding stripped): Python's float() and int() also
# take "1_0" (as 10), "inf" and "nan", which no sensor sends and a corrupted line can
# look like.
_NUMBER = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_COUNTER = re.compile(rb"\+?\d+")


@dataclass(frozen=True, slots=True)
class RawSample:
    """A sample as the sensor reported it, before scaling, tare and time mapping."""

    value: float
    counter: int | None = None  # the sensor's sample counter, if it sends one
    t_us: int | None = None  # the sensor's clock (u32 µs), if it sends one


class SampleDecoder(Protocol):
    counters: DecoderCounters
    counter_modulo: int

    def feed(self, data: bytes) -> list[RawSample]: ...

    def reset(self) -> None: ...


def _any_finite(value: float) -> bool:
    return True


class BinarySampleDecoder:
    """fcpd's SENSOR_SAMPLE frames (docs/protocols.md). Frames of other types are valid
    but ignored (counted in ``ignored_frames_n``); a SENSOR_SAMPLE with the wrong payload
    size, a non-finite value or one ``value_ok`` refuses is a bad frame."""

    counter_modulo = 1 << 32

    def __init__(self, value_ok: Callable[[float], bool] = _any_finite) -> None:
        self._value_ok = value_ok
        self._frames = FrameDecoder(accept=self._accept)
        self.counters = self._frames.counters
        self.ignored_frames_n = 0
        self._out: list[RawSample] = []

    def reset(self) -> None:
        self._frames.reset()

    def _accept(self, frame: Frame) -> bool:
        if frame.type != MsgType.SENSOR_SAMPLE:
            self.ignored_frames_n += 1
            return True
        s = parse_sensor_sample(frame.payload)
        if s is None or not self._value_ok(s.value):
            return False
        self._out.append(RawSample(s.value, s.counter, s.t_us))
        return True

    def feed(self, data: bytes) -> list[RawSample]:
        self._out = []
        self._frames.feed(data)
        return self._out


class AsciiLineDecoder:
    """One sample per line; the fields are chosen by :class:`AsciiFormatConfig`.

    Lines end in LF (a CR before it is ignored); blank lines are skipped; a line that does
    not parse, is longer than ``max_line_bytes`` or has a value ``value_ok`` refuses, is a
    bad line and counted.
    """

    def __init__(self, cfg: AsciiFormatConfig,
                 value_ok: Callable[[float], bool] = _any_finite) -> None:
        self.cfg = cfg
        self._value_ok = value_ok
        self.counters = DecoderCounters()
        self.counter_modulo = cfg.counter_modulo
        self._sep: bytes | None = cfg.separator.encode() if cfg.separator else None
        self._buf = bytearray()
        self._overlong = False  # discarding the rest of a too-long line

    def reset(self) -> None:
        if self._buf:
            self.counters.discarded_bytes_n += len(self._buf)
        self._buf.clear()
        # After a reconnect the first line may start mid-way; it will fail to parse or,
        # worse, parse as a shorter number: drop everything up to the first line end.
        self._overlong = True

    def _bad(self, n_bytes: int) -> None:
        c = self.counters
        c.bad_frames_n += 1
        c.consecutive_bad_n += 1
        c.resyncs_n += 1
        c.discarded_bytes_n += n_bytes

    def feed(self, data: bytes) -> list[RawSample]:
        buf = self._buf
        buf += data
        out: list[RawSample] = []
        start = 0
        max_n = self.cfg.max_line_bytes
        while True:
            end = buf.find(b"\n", start)
            if end < 0:
                break
            line = bytes(buf[start:end])
            start = end + 1
            if self._overlong:
                self._overlong = False
                self.counters.discarded_bytes_n += len(line) + 1
                continue
            if len(line) > max_n:
                self._bad(len(line) + 1)
                continue
            sample = self._parse(line.rstrip(b"\r"))
            if sample is None:
                continue
            out.append(sample)
        if start:
            del buf[:start]
        if len(buf) > max_n:
            # No line end in sight: drop what we hold and the rest of this line.
            if not self._overlong:
                self._bad(len(buf))
            else:
                self.counters.discarded_bytes_n += len(buf)
            buf.clear()
            self._overlong = True
        return out

    def _parse(self, line: bytes) -> RawSample | None:
        if not line.strip():
            return None
        fields = line.split(self._sep) if self._sep is not None else line.split()
        cfg = self.cfg
        try:
            value_text = fields[cfg.value_field].strip()
            counter_text = fields[cfg.counter_field].strip() if cfg.counter_field >= 0 else None
        except IndexError:
            self._bad(len(line) + 1)
            return None
        if _NUMBER.fullmatch(value_text) is None or (
                counter_text is not None and _COUNTER.fullmatch(counter_text) is None):
            self._bad(len(line) + 1)
            return None
        value = float(value_text)
        counter = int(counter_text) if counter_text is not None else None
        if not math.isfinite(value) or not self._value_ok(value):  # 1e999, or scaled
            self._bad(len(line) + 1)
            return None
        c = self.counters
        c.frames_n += 1
        c.consecutive_bad_n = 0
        if counter is not None:
            counter %= self.counter_modulo
        return RawSample(value, counter)
