"""Configuration of the PLC link (``[links.plc]``): pydantic models with bounded fields.

Every model forbids unknown keys; every validator names the field it rejects. These models
do not import :mod:`fcpd.config`, so that module can embed :class:`PlcConfig` freely.
"""

from __future__ import annotations

import re
from typing import Annotated, Literal, Self

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator

from fcpd.drivers.ads.ams import AMS_TCP_PORT, NetId
from fcpd.drivers.ads.plctypes import PlcType, StructLayout

MotionField = Literal["printing", "head_speed_mm_s", "x_mm", "y_mm", "layer", "gcode_line", "_"]

# IEC identifiers joined by dots, with optional array indices: MAIN.axX.NcToPlc.ActVelo,
# GVL.aTemps[3]. Anything else cannot be a TwinCAT symbol name.
_SYMBOL_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\[\d+(,\d+)*\])?(\.[A-Za-z_][A-Za-z0-9_]*"
                        r"(\[\d+(,\d+)*\])?)*$")


def _check_symbol(name: str) -> str:
    if not _SYMBOL_RE.match(name):
        raise ValueError(
            f"{name!r} is not a PLC symbol name (identifiers joined by dots, e.g."
            " 'GVL_Fcpd.stMotion' or 'MAIN.bPrinting')")
    return name


def as_tuple(v: object) -> object:
    """A list as a tuple, anything else as it is: TOML's arrays are lists, and fcpd
    validates files in strict mode (fcpd.config.parse_config), which takes a tuple only."""
    return tuple(v) if isinstance(v, list) else v


class _Section(BaseModel):
    # As fcpd/config.py's sections: NaN is "not a finite number" (it read "less than or
    # equal to 30": a review, 2026-12-21).
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class AdsLinkConfig(_Section):
    """Where the PLC is and how fcpd keeps the link to it alive."""

    host: str = Field(default="127.0.0.1", min_length=1, max_length=253,
                      description="IP or host name of the PLC (its AMS router)")
    tcp_port: int = Field(default=AMS_TCP_PORT, ge=1, le=65535)
    target_net_id: str = Field(default="127.0.0.1.1.1",
                               description="the PLC's AMS NetId (TwinCAT: System > Routes)")
    target_port: int = Field(default=851, ge=1, le=65535,
                             description="AMS port: 851 = first TwinCAT 3 PLC runtime")
    # None: this host's IP on the PLC-facing socket plus ".1.1", as AdsLib does. The PLC
    # must have a static route for exactly this NetId, or every request times out.
    local_net_id: str | None = None
    local_port: int = Field(default=30000, ge=1, le=65535)
    request_timeout_s: float = Field(default=0.5, ge=0.01, le=30.0)
    connect_timeout_s: float = Field(default=1.0, ge=0.05, le=30.0)
    # 40 ms x 3 misses: the link is declared lost 120-170 ms after the PLC goes silent,
    # inside the 200 ms the safety design allows, with room for timer jitter. 0 switches
    # the heartbeat off (only for peers that cannot take two requests in flight, such as
    # pyads's test server).
    heartbeat_interval_s: float = Field(default=0.04, ge=0.0, le=10.0)
    heartbeat_misses: int = Field(default=3, ge=1, le=100)
    reconnect_initial_s: float = Field(default=0.1, ge=0.01, le=10.0)
    # A cap of 1 s keeps a returning PLC reconnected within ~1 s (the acceptance asks 2 s).
    reconnect_max_s: float = Field(default=1.0, ge=0.01, le=60.0)
    fail_after_attempts: int = Field(default=5, ge=1, le=1000,
                                     description="failed connects in a row before 'failed'")
    # How often the symbol version (0xF008) is read to notice an online change; 0 = never.
    symbol_version_poll_s: float = Field(default=0.5, ge=0.0, le=60.0)
    max_pending: int = Field(default=256, ge=1, le=65536)

    @field_validator("target_net_id")
    @classmethod
    def _target_net_id(cls, v: str) -> str:
        NetId.parse(v)
        return v

    @field_validator("local_net_id")
    @classmethod
    def _local_net_id(cls, v: str | None) -> str | None:
        if v is not None:
            NetId.parse(v)
        return v

    @model_validator(mode="after")
    def _backoff_order(self) -> Self:
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError(
                f"reconnect_max_s: must be at least reconnect_initial_s"
                f" ({self.reconnect_initial_s}) (got {self.reconnect_max_s})")
        if 0 < self.heartbeat_interval_s < 0.005:
            raise ValueError(
                f"heartbeat_interval_s: 0 (off) or at least 0.005 (got"
                f" {self.heartbeat_interval_s})")
        return self


class SymbolRef(_Section):
    """One PLC variable: its name, its type and a factor to fcpd's units."""

    name: str = Field(min_length=1, max_length=255)
    type: PlcType
    scale: float = Field(default=1.0, ge=-1e6, le=1e6)

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return _check_symbol(v)


# LREALs first, then DINTs, then the BOOL: every field then sits at the same offset with
# pack_mode 1 and with TwinCAT's natural alignment, so a forgotten attribute costs nothing.
DEFAULT_STRUCT_FIELDS: tuple[tuple[MotionField, PlcType], ...] = (
    ("head_speed_mm_s", "LREAL"), ("x_mm", "LREAL"), ("y_mm", "LREAL"),
    ("layer", "DINT"), ("gcode_line", "DINT"), ("printing", "BOOL"),
)


class PlcMotionConfig(_Section):
    """What to read from the PLC and how, to follow the motion."""

    # "struct": one packed struct read by one handle (recommended: one consistent
    # snapshot per PLC cycle). "symbols": one variable per field.
    source: Literal["struct", "symbols"] = "struct"
    struct_symbol: str = Field(default="GVL_Fcpd.stMotion", min_length=1, max_length=255)
    # A TOML array of arrays is lists, which strict validation refuses for tuples.
    struct_fields: Annotated[
        tuple[Annotated[tuple[MotionField, PlcType], BeforeValidator(as_tuple)], ...],
        BeforeValidator(as_tuple)] = DEFAULT_STRUCT_FIELDS
    printing: SymbolRef | None = None
    head_speed_mm_s: SymbolRef | None = None
    x_mm: SymbolRef | None = None
    y_mm: SymbolRef | None = None
    layer: SymbolRef | None = None
    gcode_line: SymbolRef | None = None
    # "cyclic": the PLC sends every cycle_s; "on_change": only when a value changed;
    # "poll": fcpd reads every cycle_s (struct by handle, symbols by one sum-read).
    update: Literal["cyclic", "on_change", "poll"] = "cyclic"
    cycle_s: float = Field(default=0.01, ge=0.001, le=1.0)
    max_delay_s: float = Field(default=0.0, ge=0.0, le=1.0)
    # Data older than this is stale: the guard must treat the PLC as lost.
    stale_after_s: float = Field(default=0.1, ge=0.005, le=10.0)
    speed_scale: float = Field(default=1.0, gt=0.0, le=1e6,
                               description="struct source: PLC speed unit to mm/s")
    position_scale: float = Field(default=1.0, gt=0.0, le=1e6,
                                  description="struct source: PLC position unit to mm")

    @field_validator("struct_symbol")
    @classmethod
    def _struct_symbol(cls, v: str) -> str:
        return _check_symbol(v)

    @model_validator(mode="after")
    def _complete(self) -> Self:
        if self.source == "struct":
            names = [f for f, _ in self.struct_fields if f != "_"]
            for need in ("printing", "head_speed_mm_s"):
                if need not in names:
                    raise ValueError(f"struct_fields: must include {need!r} (got {names})")
            dup = {n for n in names if names.count(n) > 1}
            if dup:
                raise ValueError(f"struct_fields: {sorted(dup)} appear more than once")
            StructLayout(self.struct_fields)
        else:
            for need in ("printing", "head_speed_mm_s"):
                if getattr(self, need) is None:
                    raise ValueError(f"{need}: required when source = 'symbols'")
        if self.cycle_s >= self.stale_after_s and self.update != "on_change":
            raise ValueError(
                f"stale_after_s: must be longer than cycle_s ({self.cycle_s}), or every"
                f" sample would look stale (got {self.stale_after_s})")
        return self


class PlcFaultConfig(_Section):
    """A PLC variable fcpd sets TRUE on a fault, so the PLC program can pause the print."""

    symbol: str = Field(min_length=1, max_length=255)
    type: Literal["BOOL"] = "BOOL"

    @field_validator("symbol")
    @classmethod
    def _symbol(cls, v: str) -> str:
        return _check_symbol(v)


class PlcConfig(AdsLinkConfig):
    """``[links.plc]``: the link, the motion it follows, and an optional fault flag."""

    motion: PlcMotionConfig = PlcMotionConfig()
    fault: PlcFaultConfig | None = None
