"""How many windows fcpd's tuner needs when a window's cost carries a chosen noise.

A real window's RMSE is the controller's true expected cost (bench.truecost) times the
window's own luck: the sensor drift, the gear ripple's phase, where the window falls in the
layer, the predecessor's state. This replaces that luck by a controlled one: each window
reports ``TrueCost(gains) · exp(σ·ε)``, ε standard normal (seeded, iid), and the tuner runs
as the daemon's does. At σ = 0 it measures the optimiser alone; raising σ to the
plant's window-to-window noise (0.17 on the default plant, bench.window_noise) shows how
much of the windows the tuner needs is the noise's.

Scored like the peer benchmark (bench.scoring.windows_to against the f* of
``bench/results/peers-scored.json``), on the same true-cost contexts.

    python -m bench.noise_ceiling --sigmas 0 0.05 0.1 0.17 --seeds 10 --reference 0.3 \\
        [--scored bench/results/peers-scored.json]
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench import methods
from bench.fastplant import WindowResult
from bench.incumbent_gap import PEERS_SCORED, f_star_of
from bench.methods import FcpdMethod, parse_overrides
from bench.plants import plant_config
from bench.scoring import median_cell, p90, windows_cell, windows_to
from bench.truecost import TrueCost
from fcpd.config import FcpdConfig
from fcpd.loop.gains import Gains


def run(true_cost: Callable[[Gains], float], cfg: FcpdConfig, seed: int, sigma: float,
        windows: int, overrides: dict[str, Any] | None = None) -> np.ndarray:
    """The incumbent's true cost after each window of one synthetic print at
    ``cfg.control.reference_n``: each window tells the tuner ``true_cost(gains)`` times
    exp(σ·ε), and the tuner is driven as the peer benchmark drives it
    (bench.methods.FcpdMethod, which reads the incumbent after the next ``ask``)."""
    rng = np.random.default_rng(50_000 + seed)

    def window(g: Gains) -> WindowResult:
        cost = true_cost(g) * math.exp(sigma * float(rng.standard_normal()))
        return WindowResult(cost, math.nan, math.nan, math.nan)

    rows = methods.run(FcpdMethod(cfg, seed, tuner_overrides=overrides), cfg, seed, windows,
                       window)
    return np.array([true_cost(Gains(*r["incumbent"])) for r in rows])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", default="default")
    ap.add_argument("--reference", type=float, default=0.3)
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.17])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--windows", type=int, default=60)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON",
                    help="tuner config overrides, e.g. explore_probability=0")
    ap.add_argument("--out", type=Path, help="write the curves here (JSON)")
    ap.add_argument("--scored", type=Path, default=PEERS_SCORED,
                    help="the peer scoring whose f* the curves are scored against")
    args = ap.parse_args()
    overrides = parse_overrides(args.set)
    try:
        f_star = f_star_of(args.scored, args.plant, args.reference)
    except LookupError as exc:
        ap.error(f"--scored {exc}")
    tc = TrueCost(plant_config(args.plant, args.reference), args.reference)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    out: dict[str, Any] = {"plant": args.plant, "reference_n": args.reference,
                           "f_star": f_star, "overrides": overrides, "curves": {}}
    print(f"{args.plant} {args.reference:g} N, f* = {f_star:.4f} N, seeds"
          f" {seeds.start}-{seeds.stop - 1}, overrides {overrides or 'none'}")
    print("| σ | to 10 %, median | P90 | to 5 %, median | regret @20 | regret @60 |")
    print("|---|---|---|---|---|---|")
    for sigma in args.sigmas:
        curves = np.array([run(tc, tc.cfg, s, sigma, args.windows, overrides)
                           for s in seeds])
        out["curves"][str(sigma)] = curves.tolist()
        w10 = [windows_to(c, f_star, 0.10) for c in curves]
        w5 = [windows_to(c, f_star, 0.05) for c in curves]
        r20 = np.median(curves[:, min(19, args.windows - 1)] / f_star - 1)
        r60 = np.median(curves[:, -1] / f_star - 1)
        print(f"| {sigma:g} | {median_cell(w10, args.windows)}"
              f" | {windows_cell(p90(w10), args.windows)}"
              f" | {median_cell(w5, args.windows)}"
              f" | {100 * r20:.1f} % | {100 * r60:.1f} % |", flush=True)
    if args.out:
        args.out.write_text(json.dumps(out))


if __name__ == "__main__":
    main()
