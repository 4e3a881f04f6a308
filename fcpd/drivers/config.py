"""Configuration of the serial/TCP links: ``[links.sensor]`` and ``[links.stepper]``.

The same conventions as :mod:`fcpd.config`: unknown keys are errors, every number is
bounded, checks across fields raise ``"field: message"`` so the error formatter names the
field. :class:`LinksConfig` is the ``[links]`` section the daemon's config hooks in.
"""

from __future__ import annotations

import codecs
import math
from typing import Annotated, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from fcpd.drivers.ads.config import PlcConfig
from fcpd.drivers.url import LinkUrl, LinkUrlError, SerialUrl, parse_link_url


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class LinkConfig(_Section):
    """One byte-stream link and how fcpd keeps it up."""

    url: str = Field(min_length=1, max_length=4096)
    # Back-off between connection attempts: starts here, doubles, stops at the cap. The cap
    # bounds how late fcpd notices a device that came back: at most 1.5 s keeps a replug
    # within the 2 s goal (docs/protocols.md, "Reconnecting").
    backoff_initial_s: float = Field(default=0.1, ge=0.01, le=1.0)
    backoff_max_s: float = Field(default=1.0, ge=0.05, le=1.5)
    connect_timeout_s: float = Field(default=2.0, gt=0.0, le=60.0)
    # No byte for this long on an open link: treat it as dead and reconnect (a half-open
    # TCP connection or a hung adapter shows up as silence). 0 disables.
    idle_timeout_s: float = Field(default=1.0, ge=0.0, le=600.0)
    # Bytes fcpd lets pile up for a peer that does not read; past it, writes drop the
    # oldest pending bytes (newest command wins) or are refused, and are counted.
    write_buffer_bytes: int = Field(default=4096, ge=64, le=1 << 20)
    overflow: Literal["drop_oldest", "refuse"] = "drop_oldest"
    # Consecutive failed attempts before the link gives up (state "failed"); 0: never.
    give_up_after_n: int = Field(default=0, ge=0, le=1_000_000)

    @model_validator(mode="after")
    def _check_url(self) -> Self:
        try:
            parse_link_url(self.url)
        except LinkUrlError as exc:
            raise ValueError(f"url: {exc}") from exc
        if self.backoff_max_s < self.backoff_initial_s:
            raise ValueError(f"backoff_max_s: must be at least backoff_initial_s"
                             f" ({self.backoff_initial_s}) (got {self.backoff_max_s})")
        return self

    @property
    def parsed_url(self) -> LinkUrl:
        return parse_link_url(self.url)

    @property
    def is_serial(self) -> bool:
        return isinstance(self.parsed_url, SerialUrl)


class AsciiFormatConfig(_Section):
    """One sample per text line, e.g. ``1234,0.2513`` or ``F 0.2513 N``."""

    # Field separator; "" splits on any run of whitespace.
    separator: str = Field(default=",", max_length=8)
    value_field: int = Field(default=0, ge=0, le=63)
    # The field holding the sensor's sample counter, -1 if the lines carry none (then
    # sequence numbers are assigned on arrival and lost lines are invisible).
    counter_field: int = Field(default=-1, ge=-1, le=63)
    # The counter wraps to 0 at this value (256 for a u8, 65536 for a u16, ...).
    counter_modulo: int = Field(default=2**32, ge=2, le=2**64)
    max_line_bytes: int = Field(default=128, ge=8, le=4096)

    @model_validator(mode="after")
    def _distinct_fields(self) -> Self:
        if self.counter_field == self.value_field:
            raise ValueError(f"counter_field: must differ from value_field ({self.value_field})")
        if self.separator and self.separator.strip("\r\n") != self.separator:
            raise ValueError("separator: must not contain a line break")
        return self


class TareConfig(_Section):
    """How the sensor's zero is set when fcpd first connects (and on an explicit tare).

    ``average``: the mean of the first ``samples_n`` samples becomes zero (the nozzle must
    be unloaded then); ``command``: ``command`` is sent to the sensor, which zeroes itself;
    ``none``: only ``offset_n`` applies.
    """

    mode: Literal["none", "average", "command"] = "none"
    samples_n: int = Field(default=100, ge=1, le=100_000)
    # Sent as UTF-8 with escapes: "\r\n" in TOML is already a CR LF.
    command: str = Field(default="", max_length=256)

    @model_validator(mode="after")
    def _command_given(self) -> Self:
        if self.mode == "command" and not self.command:
            raise ValueError('command: tare mode "command" needs the command string to send')
        # Decoded here, so a bad escape is a config error: decoded at connect, it failed
        # inside the link's listener, the sensor was never tared, and fcpd started anyway.
        self.command_bytes()
        return self

    def command_bytes(self) -> bytes:
        """``command`` as sent: UTF-8, with backslash escapes (``\\r``, ``\\x1b``) decoded
        to the bytes they name. Raises ValueError naming a bad escape."""
        try:
            return codecs.decode(self.command, "unicode_escape").encode("latin-1")
        except (UnicodeDecodeError, UnicodeEncodeError) as exc:
            raise ValueError(
                f"command: {exc.reason} in {self.command!r} (escapes: \\r, \\n, \\t,"
                " \\xHH for one byte)") from exc


class SensorLinkConfig(LinkConfig):
    """``[links.sensor]``: the force sensor."""

    format: Literal["binary", "ascii"] = "binary"
    rate_hz: float = Field(default=1000.0, ge=1.0, le=20_000.0, description="nominal")
    # force_n = value * scale + offset_n (then minus the tare).
    scale: float = Field(default=1.0, allow_inf_nan=False)
    offset_n: float = Field(default=0.0, ge=-1e6, le=1e6)
    # read() gives up after this many sample periods without a sample (the guard's rule).
    dropout_periods: int = Field(default=3, ge=1, le=1000)
    ascii: AsciiFormatConfig = AsciiFormatConfig()
    tare: TareConfig = TareConfig()

    @model_validator(mode="after")
    def _scale_nonzero(self) -> Self:
        if self.scale == 0.0 or not math.isfinite(self.scale):
            raise ValueError(f"scale: must be a finite non-zero number (got {self.scale})")
        if 0.0 < self.idle_timeout_s < 3.0 * self.period_s:
            raise ValueError(f"idle_timeout_s: must be 0 or at least 3 sample periods"
                             f" ({3.0 * self.period_s:g} s) (got {self.idle_timeout_s})")
        return self

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


class StepperLinkConfig(LinkConfig):
    """``[links.stepper]``: the Pi-side stepper agent (docs/protocols.md)."""

    steps_per_mm: Annotated[float, Field(gt=0.0, le=100_000.0)] = Field(
        default=400.0, description="steps per mm of filament")
    filament_diameter_mm: float = Field(default=1.75, gt=0.0, le=5.0)
    # The PC refuses to command more than this (the agent has its own limit too).
    max_steps_s: float = Field(default=50_000.0, gt=0.0, le=1_000_000.0)
    # The agent stops the motor when no valid feed command arrived for this long. The
    # safety rule is at most 5 control periods (5 ms at 1 kHz); the agent may lower it
    # further (its --max-deadman-ms) but never raise it.
    deadman_ms: int = Field(default=5, ge=1, le=1000)
    heartbeat_s: float = Field(default=0.05, ge=0.005, le=5.0)
    # No status from the agent for this long: the agent is reported as not answering.
    ack_timeout_s: float = Field(default=0.25, ge=0.01, le=10.0)
    invert_direction: bool = False

    @model_validator(mode="after")
    def _check_heartbeat(self) -> Self:
        # The silence is judged at each heartbeat, so a heartbeat slower than the timeout
        # stretched the timeout to it (ack_timeout_s 0.1 with heartbeat_s 1: 0.98 s).
        if not self.heartbeat_s < self.ack_timeout_s:
            raise ValueError(f"heartbeat_s: must be below ack_timeout_s ({self.ack_timeout_s}),"
                             f" which is judged at each heartbeat (got {self.heartbeat_s})")
        return self


class LinksConfig(_Section):
    """``[links]``: the real hardware links; a missing one is not used."""

    sensor: SensorLinkConfig | None = None
    stepper: StepperLinkConfig | None = None
    plc: PlcConfig | None = None
