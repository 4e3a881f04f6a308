"""Compare tuner variants on the simulated tower, same seeds, side by side.

Each variant is a set of config overrides. For each run it reports the observed RMSE of the
incumbent after 10, 20, 30 and 60 windows (the incumbent's own window; a truer score by
re-simulation is the job of the sample-efficiency benchmark).

Run: ``python -m bench.tuning_variants --seeds 5 --reference 0.3``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
from typing import Any

from fcpd.config import FcpdConfig, LogConfig, load_default_config
from fcpd.daemon import Daemon, Hal
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.logs import configure_logging

VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "log (default)": {},
    "linear": {"tuner": {"cost_model": "linear"}},
    "log, n_initial=8": {"tuner": {"n_initial": 8}},
}
CHECKPOINTS = (10, 20, 30, 60)


async def one_run(cfg: FcpdConfig) -> list[float]:
    printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
    hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
    best_obs: list[float] = []

    async def on_window(ev: Any) -> None:
        best_obs.append(ev.best.observed_cost if ev.best else float("nan"))

    daemon = Daemon(cfg, hal, virtual_time=True, max_windows=cfg.sim.windows,
                    seed=cfg.sim.seed, on_window=on_window)
    await daemon.run()
    return best_obs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--reference", type=float, default=0.3)
    ap.add_argument("--windows", type=int, default=60)
    args = ap.parse_args()
    base = load_default_config()
    configure_logging(LogConfig(level="warning"))
    out: dict[str, Any] = {}
    for name, over in VARIANTS.items():
        rows = []
        for seed in range(1, args.seeds + 1):
            o = {k: dict(v) for k, v in over.items()}
            o.setdefault("control", {})["reference_n"] = args.reference
            o.setdefault("sim", {}).update(seed=seed, windows=args.windows)
            rows.append(asyncio.run(one_run(base.with_overrides(o))))
        out[name] = {
            f"w{c}": statistics.median(r[c - 1] for r in rows)
            for c in CHECKPOINTS if c <= args.windows
        }
        print(name, {k: round(v, 4) for k, v in out[name].items()}, flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
