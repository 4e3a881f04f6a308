"""Loop-timing benchmark: how late is each control command against its ideal tick?

Measures, in one run and side by side:

* **fcpd**: the real ControlLoop against the simulated printer on the real clock: the
  sample clock thread sleeps to absolute deadlines and hands samples to the event loop; the
  figure is (time the feed command was sent) − (the sample's ideal tick);
* **asyncio.sleep**: a plain ``await asyncio.sleep(period)`` loop: wake-up − intended wake-up;
* **bare thread**: a thread sleeping to absolute ``perf_counter`` deadlines: wake − deadline,
  the machine's practical limit.

Run: ``python -m bench.loop_timing --rate 1000 --seconds 10``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import threading
import time

import numpy as np

from fcpd.config import FcpdConfig
from fcpd.hal.interfaces import FeedDrive
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.loop.control import ControlLoop
from fcpd.loop.gains import Gains


def stats_us(late_s: list[float], seconds: float) -> dict[str, float]:
    """Lateness percentiles, and the tick rate actually achieved (a loop that drifts
    ticks less often than asked)."""
    a = np.abs(np.asarray(late_s[100:])) * 1e6  # skip start-up
    return {"ticks_per_s": round(len(late_s) / seconds, 1),
            "p50_us": float(np.percentile(a, 50)),
            "p99_us": float(np.percentile(a, 99)), "max_us": float(a.max())}


class TimedFeed(FeedDrive):
    def __init__(self, inner: FeedDrive) -> None:
        self.inner = inner
        self.late_s: list[float] = []

    def send(self, q_mm3_s: float, t_s: float) -> None:
        if not math.isnan(t_s):  # stop() sends NaN
            self.late_s.append(time.perf_counter() - t_s)
        self.inner.send(q_mm3_s, t_s)


async def fcpd_loop(rate_hz: float, seconds: float) -> tuple[dict[str, float], int]:
    cfg = FcpdConfig()
    printer = SimulatedPrinter(cfg.sim, rate_hz, realtime=True)
    feed = TimedFeed(printer.feed)
    loop = ControlLoop(
        cfg.control.model_copy(update={"rate_hz": rate_hz}), cfg.window, printer.sensor, feed,
        printer.motion, printer.clock, Gains(20, 40, 20, 0), wait_for_gains=False,
    )
    task = asyncio.create_task(loop.run())
    await asyncio.sleep(seconds)
    loop.request_stop()
    await task
    printer.close()
    return stats_us(feed.late_s, seconds), loop.stats.missed_cycles_n


async def sleep_loop(rate_hz: float, seconds: float) -> dict[str, float]:
    period = 1.0 / rate_hz
    late: list[float] = []
    end = time.perf_counter() + seconds
    while (t := time.perf_counter()) < end:
        await asyncio.sleep(period)
        late.append(time.perf_counter() - (t + period))
    return stats_us(late, seconds)


def bare_thread(rate_hz: float, seconds: float) -> dict[str, float]:
    period = 1.0 / rate_hz
    late: list[float] = []

    def run() -> None:
        deadline = time.perf_counter()
        end = deadline + seconds
        while deadline < end:
            deadline += period
            delay = deadline - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            late.append(time.perf_counter() - deadline)

    th = threading.Thread(target=run)
    th.start()
    th.join()
    return stats_us(late, seconds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    fcpd_stats, missed = asyncio.run(fcpd_loop(args.rate, args.seconds))
    result = {
        "rate_hz": args.rate,
        "fcpd": {**fcpd_stats, "missed_cycles": missed},
        "asyncio_sleep": asyncio.run(sleep_loop(args.rate, args.seconds)),
        "bare_thread": bare_thread(args.rate, args.seconds),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
