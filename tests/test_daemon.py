"""The daemon: both tasks wired over the simulated HAL, on virtual and on real time."""

from __future__ import annotations

import asyncio
import itertools

from fcpd.config import FcpdConfig
from fcpd.daemon import Daemon, Hal
from fcpd.hal.sim.printer import SimulatedPrinter


def test_daemon_leaves_no_task_behind() -> None:

    cfg = FcpdConfig().with_overrides({"window": {"duration_s": 2.0}})

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        result = await Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1).run()
        assert [r.index for r in result.records] == [1, 2, 3]
        assert asyncio.all_tasks() == {asyncio.current_task()}

    asyncio.run(main())


def test_realtime_mode_tunes_with_the_numerics_in_a_worker_process() -> None:
    """On the real clock the GP runs in a worker process while the old gains keep running."""

    cfg = FcpdConfig().with_overrides({
        "window": {"duration_s": 1.0, "settle_s": 0.1, "warmup_s": 0.1},
        "tuner": {"n_initial": 1},  # windows 3 and 4 are GP proposals, from the worker
        "sim": {"realtime": True},
    })

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=False, max_windows=4, seed=1)
        try:
            result = await daemon.run()
        finally:
            printer.close()
        ok = [r for r in result.records if r.status == "ok"]
        assert [r.index for r in ok] == [1, 2, 3, 4]
        assert daemon.tuner is not None and daemon.tuner.last_ei is not None
        # Each window opens after the previous one ends: the gap is the tuner's answer time.
        for a, b in itertools.pairwise(ok):
            assert b.t_start_s >= a.t_end_s
        assert result.stats.ticks_n > 0.9 * result.stats.elapsed_s * cfg.control.rate_hz

    asyncio.run(main())
