"""The whole emulated printer as ``fcpd run`` sees it: sensor, stepper agent and PLC.

:func:`start_emulated_printer` reads the ``[links]`` of a config and serves what they name:
the simulated plant's force stream and stepper agent (:func:`start_emulator`) on the
sensor's and the stepper's addresses, and — when ``[links.plc]`` is set — a fake TwinCAT PLC
(:class:`~fcpd.drivers.ads.fakeplc.FakePlc`) on the PLC's host and port, with its NetId and
AMS port, publishing the plant's own tower motion in the configured struct or symbols.
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass, field
from typing import Any

from fcpd.config import FcpdConfig
from fcpd.drivers.ads.config import PlcConfig, SymbolRef
from fcpd.drivers.ads.fakeplc import FAULT_SYMBOL, MOTION_SYMBOLS, FakePlc, install_motion_symbols
from fcpd.drivers.ads.plctypes import StructLayout, Value
from fcpd.drivers.url import SerialUrl, TcpUrl
from fcpd.emulate.emulator import Emulator, SensorFormat, Transport, start_emulator
from fcpd.emulate.plant import EmulatedPlant
from fcpd.stepper_agent.agent import AgentLimits

# The fake PLC refreshes its variables at least this often (a TwinCAT task cycle).
PLC_TASK_S = 0.01


class EmulateConfigError(Exception):
    """The config does not say what to emulate; the message names the section."""


@dataclass
class EmulatedPrinter:
    """The running emulator and fake PLC; :meth:`close` stops both."""

    emulator: Emulator
    plc: FakePlc | None
    plc_cfg: PlcConfig | None
    fault_symbol: str | None
    _tasks: list[asyncio.Task[None]] = field(default_factory=list)

    def links_config(self, cfg: FcpdConfig, **sensor: Any) -> FcpdConfig:
        """``cfg`` with ``[links]`` pointing at what actually listens (for port 0 in tests);
        ``sensor`` overrides ``[links.sensor]`` fields."""
        links = cfg.links.model_dump()
        links["sensor"].update(url=self.emulator.sensor_url, **sensor)
        links["stepper"]["url"] = self.emulator.stepper_url
        if self.plc is not None and links.get("plc") is not None:
            links["plc"]["tcp_port"] = self.plc.port
        return cfg.with_overrides({"links": links}, source="emulated links")

    def fault_flag(self) -> bool | None:
        """The PLC's fcpd fault flag as fcpd last wrote it (None without a PLC)."""
        if self.plc is None or self.fault_symbol is None:
            return None
        return bool(self.plc.get(self.fault_symbol))

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self.plc is not None:
            await self.plc.stop()
        await self.emulator.close()


def _tcp(url: str, section: str, transport: str) -> TcpUrl:
    from fcpd.drivers.url import parse_link_url

    parsed = parse_link_url(url)
    if not isinstance(parsed, TcpUrl):
        raise EmulateConfigError(
            f"[links.{section}] url = {url!r}: --transport {transport} serves tcp://HOST:PORT"
            f" addresses; use --transport pty for a serial:// path")
    return parsed


def _pty(url: str, section: str) -> SerialUrl:
    from fcpd.drivers.url import parse_link_url

    parsed = parse_link_url(url)
    if not isinstance(parsed, SerialUrl):
        raise EmulateConfigError(
            f"[links.{section}] url = {url!r}: --transport pty publishes a pseudo-terminal at"
            " a serial:///PATH (e.g. serial:///tmp/fcpd-sensor.tty); use --transport tcp for"
            " tcp:// addresses")
    return parsed


def _plc_motion_source(plant: EmulatedPlant, plc: PlcConfig) -> dict[str, Value]:
    """The plant's tower motion now, in the PLC's units."""
    m = plant.motion_state()
    mc = plc.motion

    def field_scale(ref: SymbolRef | None) -> float:
        return ref.scale if ref is not None else 1.0

    if mc.source == "struct":
        speed_scale, x_scale, y_scale = mc.speed_scale, mc.position_scale, mc.position_scale
    else:
        # Each symbol's own scale, positions too (until 2026-12-20 they were sent in mm
        # whatever x_mm's scale said, so the monitor read 1000 × the plant's position).
        speed_scale = field_scale(mc.head_speed_mm_s)
        x_scale, y_scale = field_scale(mc.x_mm), field_scale(mc.y_mm)
    return {"printing": m.printing, "head_speed_mm_s": m.head_speed_mm_s / speed_scale,
            "x_mm": m.x_mm / x_scale, "y_mm": m.y_mm / y_scale, "layer": m.layer,
            "gcode_line": 1 + 4 * m.layer}


def _check_plc_symbols(plc: PlcConfig) -> None:
    m = plc.motion
    if m.source != "symbols":
        return
    known = {name.lower(): name for name, _t in MOTION_SYMBOLS.values()}
    for key in ("printing", "head_speed_mm_s", "x_mm", "y_mm", "layer", "gcode_line"):
        ref = getattr(m, key)
        if ref is not None and ref.name.lower() not in known:
            raise EmulateConfigError(
                f"[links.plc.motion.{key}] name = {ref.name!r}: the fake PLC serves the"
                f" per-field symbols {sorted(known.values())} (or use source = 'struct')")


async def start_fake_plc(
    plc_cfg: PlcConfig, plant: EmulatedPlant, *, any_port: bool = False,
) -> tuple[FakePlc, str | None]:
    """A fake PLC serving ``plant``'s motion as ``plc_cfg`` reads it; returns it and the
    fault flag's symbol (None if ``[links.plc.fault]`` is not set)."""
    _check_plc_symbols(plc_cfg)
    plc = FakePlc(net_id=plc_cfg.target_net_id, ams_port=plc_cfg.target_port,
                  host=plc_cfg.host, port=0 if any_port else plc_cfg.tcp_port)
    m = plc_cfg.motion
    writers = install_motion_symbols(plc, StructLayout(m.struct_fields), m.struct_symbol)
    fault = plc_cfg.fault.symbol if plc_cfg.fault is not None else None
    if fault is not None and fault.lower() != FAULT_SYMBOL.lower():
        plc.add_symbol(fault, "BOOL")
    await plc.start()
    plc.serve_motion(lambda: _plc_motion_source(plant, plc_cfg),
                     min(m.cycle_s, PLC_TASK_S), writers)
    return plc, fault


async def start_emulated_printer(
    cfg: FcpdConfig, *, transport: Transport = "tcp", sensor_format: SensorFormat | None = None,
    any_port: bool = False,
) -> EmulatedPrinter:
    """Serve the simulated printer on the addresses in ``cfg.links``; see the module
    docstring. ``any_port`` lets the OS pick the TCP ports (tests; see
    :meth:`EmulatedPrinter.links_config`)."""
    links = cfg.links
    if links.sensor is None or links.stepper is None:
        raise EmulateConfigError(
            "[links.sensor] and [links.stepper] must be set: they say where the emulator"
            " serves the force sensor and the stepper agent (see configs/emulated.toml)")
    fmt: SensorFormat = sensor_format or links.sensor.format
    limits = AgentLimits(max_rate_steps_s=links.stepper.max_steps_s,
                         max_deadman_ms=max(AgentLimits().max_deadman_ms,
                                            links.stepper.deadman_ms))
    common: dict[str, Any] = {
        "rate_hz": links.sensor.rate_hz, "transport": transport, "sensor_format": fmt,
        "steps_per_mm": links.stepper.steps_per_mm, "limits": limits,
    }
    if transport == "tcp":
        s_url = _tcp(links.sensor.url, "sensor", transport)
        p_url = _tcp(links.stepper.url, "stepper", transport)
        if s_url.host != p_url.host:
            raise EmulateConfigError(
                f"[links.sensor] and [links.stepper] must name the same host for the"
                f" emulator (got {s_url.host!r} and {p_url.host!r})")
        emu = await start_emulator(
            cfg.sim, host=s_url.host, sensor_port=0 if any_port else s_url.port,
            stepper_port=0 if any_port else p_url.port, **common)
    else:
        emu = await start_emulator(
            cfg.sim, sensor_pty=_pty(links.sensor.url, "sensor").path,
            stepper_pty=_pty(links.stepper.url, "stepper").path, **common)
    plc: FakePlc | None = None
    fault: str | None = None
    if links.plc is not None:
        try:
            plc, fault = await start_fake_plc(links.plc, emu.plant, any_port=any_port)
        except BaseException:
            await emu.close()
            raise
    return EmulatedPrinter(emu, plc, links.plc, fault)

