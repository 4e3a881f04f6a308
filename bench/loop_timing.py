"""Loop-timing benchmark: how late is each control command against its ideal tick?

Side by side, in interleaved rounds (the machine is shared and noisy), at 500 Hz and 1 kHz,
idle and while a GP fit runs in a worker process (as the daemon's tuner does):

* **fcpd** — the real ``ControlLoop`` against the simulated printer on the real clock, push
  mode (the tick runs in the sample-clock thread), with ``fcpd.rt.tune_for_realtime``;
* **fcpd SCHED_FIFO** — the same with ``[control] rt_priority = 50`` (needs CAP_SYS_NICE);
* **fcpd-pull** — the same loop with the sample handed over to the event loop and awaited
  by the control task (push disabled), to show what the hand-over costs;
* **asyncio.sleep** — ``while True: await asyncio.sleep(T)``;
* **bare thread** — a thread sleeping to absolute ``perf_counter`` deadlines: the machine's
  practical limit.

Figures per method: *jitter* = |time of the tick's command − ideal tick on the grid
t0 + k·T| (for asyncio.sleep also per iteration, |wake − previous wake − T|, since on the
grid it drifts without bound); *latency* = command time − time the sample was produced;
missed cycles; ticks per second achieved; CPU % of one core used by this process.
Each figure is the median over rounds.

Run: ``python -m bench.loop_timing`` (``--rounds 3 --seconds 5`` by default).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import resource
import statistics
import threading
import time
from concurrent.futures import Future
from typing import Any

import numpy as np

from fcpd.config import FcpdConfig
from fcpd.daemon import worker_pool
from fcpd.hal.interfaces import FeedDrive
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.hal.types import ForceSample
from fcpd.loop.control import ControlLoop
from fcpd.loop.gains import Gains
from fcpd.rt import tune_for_realtime, untune

SKIP = 200  # start-up ticks left out
FIFO_PRIORITY = 50  # as `[control] rt_priority = 50`; needs CAP_SYS_NICE (root here)
METHODS = ("fcpd", "fcpd SCHED_FIFO", "fcpd-pull", "asyncio.sleep", "bare thread")


def percentiles_us(values_s: list[float]) -> dict[str, float]:
    a = np.abs(np.asarray(values_s[SKIP:])) * 1e6
    return {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max())}


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class TimedFeed(FeedDrive):
    def __init__(self, inner: FeedDrive, produced_s: dict[int, float]) -> None:
        self.inner = inner
        self.produced_s = produced_s
        self.seq = 0
        self.jitter_s: list[float] = []
        self.latency_s: list[float] = []

    def send(self, q_mm3_s: float, t_s: float) -> None:
        now = time.perf_counter()
        if not math.isnan(t_s):  # stop() sends NaN
            self.jitter_s.append(now - t_s)
            self.latency_s.append(now - self.produced_s.get(self.seq, now))
        self.inner.send(q_mm3_s, t_s)


async def run_fcpd(
    rate_hz: float, seconds: float, push: bool, rt_priority: int = 0
) -> dict[str, float]:
    cfg = FcpdConfig()
    printer = SimulatedPrinter(cfg.sim, rate_hz, realtime=True, rt_priority=rt_priority)
    printer.push_enabled = push
    produced: dict[int, float] = {}
    feed = TimedFeed(printer.feed, produced)
    tick = printer._tick

    def timed_tick() -> ForceSample:
        sample = tick()
        produced[sample.seq] = time.perf_counter()
        feed.seq = sample.seq
        return sample

    printer._tick = timed_tick  # type: ignore[method-assign]
    loop = ControlLoop(
        cfg.control.model_copy(update={"rate_hz": rate_hz}), cfg.window, printer.sensor, feed,
        printer.motion, printer.clock, Gains(20, 40, 20, 0), wait_for_gains=False,
    )
    tune_for_realtime()
    c0, w0 = cpu_s(), time.perf_counter()
    task = asyncio.create_task(loop.run())
    await asyncio.sleep(seconds)
    loop.request_stop()
    await task
    cpu_pct = 100 * (cpu_s() - c0) / (time.perf_counter() - w0)
    printer.close()
    untune()
    jit = percentiles_us(feed.jitter_s)
    lat = percentiles_us(feed.latency_s)
    return {**jit, "latency_p50_us": lat["p50_us"], "latency_p99_us": lat["p99_us"],
            "missed": float(loop.stats.missed_cycles_n),
            "ticks_per_s": loop.stats.ticks_n / seconds, "cpu_pct": cpu_pct}


async def run_sleep_loop(rate_hz: float, seconds: float) -> dict[str, float]:
    period = 1.0 / rate_hz
    wakes: list[float] = []
    c0 = cpu_s()
    t0 = time.perf_counter()
    end = t0 + seconds
    while time.perf_counter() < end:
        await asyncio.sleep(period)
        wakes.append(time.perf_counter())
    cpu_pct = 100 * (cpu_s() - c0) / seconds
    per_iter = [b - a - period for a, b in zip([t0, *wakes], wakes, strict=False)]
    grid = [w - (t0 + (k + 1) * period) for k, w in enumerate(wakes)]
    g = percentiles_us(grid)
    it = percentiles_us(per_iter)
    return {**g, "iter_p50_us": it["p50_us"], "iter_p99_us": it["p99_us"],
            "ticks_per_s": len(wakes) / seconds, "cpu_pct": cpu_pct}


def run_bare_thread(rate_hz: float, seconds: float) -> dict[str, float]:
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

    c0 = cpu_s()
    th = threading.Thread(target=run)
    th.start()
    th.join()
    return {**percentiles_us(late), "ticks_per_s": len(late) / seconds,
            "cpu_pct": 100 * (cpu_s() - c0) / seconds}


# Each task the load submits runs GP steps back to back in the worker for this long. The
# daemon hands its worker one step per 10 s window; a load of single steps (25 ms each
# since the vectorised likelihood) made the loop's own process handle ~45 results a second
# in the executor's thread, which took the GIL from the control thread (1 kHz: 382 missed
# cycles in 25 s, and the bare thread's p99 rose to 1.1 ms), a cost of the benchmark's
# submission rate that the daemon never pays.
LOAD_BURST_S = 1.0


def gp_burst(X: np.ndarray, y: np.ndarray, seed: int, seconds: float) -> int:
    """In the worker: GP steps (fit + EI search) for ``seconds``; how many ran."""
    from fcpd.tuner.bo import suggest

    n, t_end = 0, time.perf_counter() + seconds
    while n == 0 or time.perf_counter() < t_end:
        suggest(X, y, 1e-3, 2048, 2, seed + n, None)
        n += 1
    return n


class GpLoad:
    """Keeps the daemon's own worker process busy with GP steps (n = 200 points), handed
    over in bursts of ``LOAD_BURST_S``."""

    def __init__(self) -> None:
        self.pool = worker_pool()
        rng = np.random.default_rng(0)
        self.X = rng.random((200, 4))
        self.y = np.sin(3 * self.X).sum(axis=1) + rng.normal(0, 0.1, 200)
        self.running = False
        self.fits = 0
        self.pool.submit(int).result()  # worker up before measuring

    def _again(self, fut: Future[Any] | None = None) -> None:
        if fut is not None:
            if fut.cancelled():  # the pool shut down (close) while a burst waited
                return
            self.fits += int(fut.result())
        if self.running:
            f = self.pool.submit(gp_burst, self.X, self.y, self.fits, LOAD_BURST_S)
            f.add_done_callback(self._again)

    def __enter__(self) -> GpLoad:
        self.running = True
        self._again()
        return self

    def __exit__(self, *exc: object) -> None:
        self.running = False

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def measure(rate_hz: float, seconds: float, rounds: int, gp: GpLoad | None) -> dict[str, Any]:
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in METHODS}
    fits0 = gp.fits if gp else 0
    for _ in range(rounds):
        with gp if gp else _Null():
            runs["bare thread"].append(run_bare_thread(rate_hz, seconds))
            runs["fcpd"].append(asyncio.run(run_fcpd(rate_hz, seconds, push=True)))
            runs["asyncio.sleep"].append(asyncio.run(run_sleep_loop(rate_hz, seconds)))
            runs["fcpd-pull"].append(asyncio.run(run_fcpd(rate_hz, seconds, push=False)))
            runs["fcpd SCHED_FIFO"].append(
                asyncio.run(run_fcpd(rate_hz, seconds, push=True, rt_priority=FIFO_PRIORITY)))
    out: dict[str, Any] = {}
    for name, rs in runs.items():
        keys = rs[0].keys()
        out[name] = {k: (sum(r[k] for r in rs) if k == "missed"
                         else statistics.median(r[k] for r in rs)) for k in keys}
    out["gp_fits"] = (gp.fits - fits0) if gp else 0
    return out


class _Null:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def table(results: dict[str, Any], rounds: int, seconds: float) -> str:
    lines = [
        f"Median of {rounds} interleaved rounds of {seconds:g} s each; jitter = |command −"
        " ideal tick|; missed = total over the rounds.",
        "",
        "| rate | load | method | ticks/s | jitter p50 | p99 | max | latency p50 | p99 |"
        " missed | CPU % |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, res in results.items():
        rate, load = key.split("/")
        for name in METHODS:
            r = res[name]
            lat = (f"{r['latency_p50_us']:.0f} µs | {r['latency_p99_us']:.0f} µs"
                   if "latency_p50_us" in r else "— | —")
            missed = f"{r['missed']:.0f}" if "missed" in r else "—"
            lines.append(
                f"| {rate} | {load} | {name} | {r['ticks_per_s']:.1f} | {r['p50_us']:.0f} µs |"
                f" {r['p99_us']:.0f} µs | {r['max_us'] / 1000:.2f} ms | {lat} | {missed} |"
                f" {r['cpu_pct']:.0f} |"
            )
        f, b, s = res["fcpd"], res["bare thread"], res["asyncio.sleep"]
        lines.append(
            f"| {rate} | {load} | **ratios** | | fcpd p99 / bare thread = "
            f"**{f['p99_us'] / b['p99_us']:.2f}×** | asyncio.sleep p99 / fcpd: grid "
            f"**{s['p99_us'] / f['p99_us']:.0f}×**, per iteration "
            f"**{s['iter_p99_us'] / f['p99_us']:.2f}×** | | | | GP fits: {res['gp_fits']} | |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", action="store_true", help="print raw results as JSON")
    args = ap.parse_args()
    gp = GpLoad()
    results: dict[str, Any] = {}
    try:
        for rate in args.rates:
            for load in ("idle", "GP fit"):
                key = f"{rate:g} Hz/{load}"
                results[key] = measure(rate, args.seconds, args.rounds,
                                       gp if load == "GP fit" else None)
                print(f"done: {key}", flush=True)
    finally:
        gp.close()
    if args.json:
        print(json.dumps(results, indent=2))
    print(table(results, args.rounds, args.seconds))


if __name__ == "__main__":
    main()
