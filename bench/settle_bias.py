"""How much of a window's cost is the previous controller's doing, by settle time.

The tuner scores each window from ``[window] settle_s`` after the gain swap. The first
seconds still carry the previous controller's state, so a good controller that follows a
bad one is blamed for part of its predecessor's error. This benchmark measures that on the
simulated plant (bench.fastplant), with common random numbers:

* a print (seed 500 + k) is warmed up and runs one window of the controller ``G``;
* from that state it forks: one branch per predecessor P (12 random gain sets in the
  box, seeded) runs a window of P and then a window of G; one more branch runs G twice;
* every fork sees the same sensor noise and motion, so G's windows differ only by what
  the predecessor left behind.

Per settle time it prints, averaged over the prints: the spread of G's ln RMSE over the
predecessors; G's mean excess after a predecessor over G after itself (the bias); and the
spread of G's settled ln RMSE over the prints (print to print: the sensor's zero drift and
where in the layer the window falls, which no settle time removes).

    python -m bench.settle_bias                  # 0.3 N, 12 prints
    python -m bench.settle_bias --reference 0.2 --prints 20
    python -m bench.settle_bias --plant stiff    # a plant the defaults were not chosen on
"""

from __future__ import annotations

import argparse

import numpy as np

from bench.fastplant import Lane
from bench.plants import plant_config
from fcpd.loop.gains import Gains

SETTLES_S = (0.0, 1.0, 2.5, 4.0, 6.0)
# Near the optimum at 0.3 N (an incumbent of the 2026-12-13 peers pass, 1.02 x f*).
GOOD = Gains(22.857, 22.854, 10.448, 100.0)


def measure(reference_n: float, prints: int, gains: Gains = GOOD,
            n_predecessors: int = 12,
            plant: str = "default") -> dict[float, tuple[float, float, float]]:
    """Per settle time: (spread over predecessors, mean excess, noise over prints)."""
    cfg = plant_config(plant, reference_n)
    rng = np.random.default_rng(0)
    box = np.array([50.0, 50.0, 100.0, 100.0])
    predecessors = [Gains(*(rng.random(4) * box)) for _ in range(n_predecessors)]
    spread: dict[float, list[float]] = {s: [] for s in SETTLES_S}
    excess: dict[float, list[float]] = {s: [] for s in SETTLES_S}
    settled: dict[float, list[float]] = {s: [] for s in SETTLES_S}
    for k in range(prints):
        base = Lane(cfg, 500 + k)
        base.warmup()
        base.window(gains)
        for settle_s in SETTLES_S:
            after = []
            for p in predecessors:
                lane = base.copy()
                lane.window(p)
                lane.settle_s = settle_s
                after.append(np.log(lane.window(gains).rmse_n))
            lane = base.copy()
            lane.window(gains)
            lane.settle_s = settle_s
            own = float(np.log(lane.window(gains).rmse_n))
            spread[settle_s].append(float(np.std(after)))
            excess[settle_s].append(float(np.mean(after)) - own)
            settled[settle_s].append(own)
    return {s: (float(np.mean(spread[s])), float(np.mean(excess[s])),
                float(np.std(settled[s]))) for s in SETTLES_S}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference", type=float, default=0.3)
    ap.add_argument("--prints", type=int, default=12)
    ap.add_argument("--plant", default="default", help="a plant of bench.plants")
    args = ap.parse_args()
    print(f"{args.plant} plant, {args.reference} N, {args.prints} prints,"
          f" G = {GOOD.as_tuple()}")
    print("| settle | spread over predecessors (std ln) | mean excess | noise over prints "
          "(std ln) |")
    print("|---|---|---|---|")
    for s, (sp, ex, no) in measure(args.reference, args.prints, plant=args.plant).items():
        print(f"| {s:.1f} s | {sp:.3f} | {100 * (np.exp(ex) - 1):+.1f} % | {no:.3f} |")


if __name__ == "__main__":
    main()
