"""Where a window's cost noise comes from: one fixed controller, many windows, many prints.

The tuner compares controllers by single-window costs, so the noise of one window's ln RMSE
at a fixed controller bounds how finely it can rank them. This deploys one controller near
the optimum for every window of each print (bench.fastplant, seeds 900 + k) and splits the
spread of ln RMSE into:

* between prints: the spread of each print's mean (the print's own sensor drift path,
  noise and start);
* within a print: what is left, with its lag-1 autocorrelation (slow drift shows as a
  positive one) and the window-to-window part, std(diff) / sqrt(2), which is what
  consecutive windows cannot share.

    python -m bench.window_noise                          # default, nodrift, stiff at 0.3 N
    python -m bench.window_noise --plants soft --prints 32
"""

from __future__ import annotations

import argparse

import numpy as np

from bench.fastplant import Lane
from bench.plants import plant_config
from bench.settle_bias import GOOD
from fcpd.loop.gains import Gains


def decompose(plant: str, reference_n: float, prints: int, windows: int,
              gains: Gains = GOOD) -> dict[str, float]:
    """The spread of ln RMSE at ``gains``, split as the module docstring says."""
    cfg = plant_config(plant, reference_n)
    costs = np.empty((prints, windows))
    for k in range(prints):
        lane = Lane(cfg, 900 + k)
        lane.warmup()
        costs[k] = [np.log(lane.window(gains).rmse_n) for _ in range(windows)]
    within = costs - costs.mean(axis=1, keepdims=True)
    lag1 = float(np.mean([np.corrcoef(w[:-1], w[1:])[0, 1] for w in within]))
    return {"total": float(costs.std()), "between": float(costs.mean(axis=1).std()),
            "within": float(within.std()), "lag1": lag1,
            "window_to_window": float(np.std(np.diff(costs, axis=1)) / np.sqrt(2))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", nargs="+", default=["default", "nodrift", "stiff"])
    ap.add_argument("--reference", type=float, default=0.3)
    ap.add_argument("--prints", type=int, default=16)
    ap.add_argument("--windows", type=int, default=60)
    args = ap.parse_args()
    print(f"{args.reference} N, {args.prints} prints x {args.windows} windows,"
          f" G = {GOOD.as_tuple()}; std of ln RMSE")
    print("| plant | total | between prints | within a print | lag-1 autocorrelation"
          " | window to window |")
    print("|---|---|---|---|---|---|")
    for plant in args.plants:
        d = decompose(plant, args.reference, args.prints, args.windows)
        print(f"| {plant} | {d['total']:.3f} | {d['between']:.3f} | {d['within']:.3f}"
              f" | {d['lag1']:+.2f} | {d['window_to_window']:.3f} |")


if __name__ == "__main__":
    main()
