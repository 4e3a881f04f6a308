"""Simulation throughput: simulated seconds per wall second.

* the bare plant: plant + sensor stepped at 1 kHz under a constant feed;
* the control tick: plant + sensor + ``ControlLoop.on_sample`` (PID, window bookkeeping);
* the whole ``fcpd --simulate`` (60 windows at 0.3 N, seed 1, tuner included).

Run: ``python -m bench.sim_throughput``
"""

from __future__ import annotations

import asyncio
import tempfile
import time
from pathlib import Path

from fcpd.config import FcpdConfig, LogConfig, load_default_config
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.logs import configure_logging
from fcpd.loop.control import ControlLoop
from fcpd.loop.gains import Gains
from fcpd.simulate import simulate

SIM_S = 60.0


def bare_plant() -> float:
    cfg = FcpdConfig()
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    printer.command_mm3_s = 2.5
    n = round(SIM_S * cfg.control.rate_hz)
    t = time.perf_counter()
    for _ in range(n):
        printer._tick()
    return SIM_S / (time.perf_counter() - t)


def control_ticks() -> float:
    cfg = FcpdConfig()
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    loop = ControlLoop(cfg.control, cfg.window, printer.sensor, printer.feed, printer.motion,
                       printer.clock, Gains(20, 40, 10, 0), wait_for_gains=False)
    n = round(SIM_S * cfg.control.rate_hz)
    t = time.perf_counter()
    for _ in range(n):
        sample = printer._tick()
        if loop.on_sample(sample):
            loop.windows.get_nowait()
            loop.propose(loop.gains)
    return SIM_S / (time.perf_counter() - t)


def whole_simulate() -> tuple[float, float]:
    configure_logging(LogConfig(level="warning"))
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        s = asyncio.run(simulate(load_default_config(), Path(tmp)))
        wall = time.perf_counter() - t
    return s["sim_s"] / wall, wall


def table() -> str:
    plant, ticks = bare_plant(), control_ticks()
    whole, wall = whole_simulate()
    return "\n".join([
        "| what | simulated s per wall s |",
        "|---|---|",
        f"| bare plant + sensor, 1 kHz | {plant:.0f} |",
        f"| plant + sensor + control tick (PID, windows) | {ticks:.0f} |",
        f"| whole `fcpd --simulate`, 60 windows, tuner included | {whole:.0f}"
        f" ({wall:.1f} s wall for 602 s printed) |",
    ])


def main() -> None:
    print(table())


if __name__ == "__main__":
    main()
