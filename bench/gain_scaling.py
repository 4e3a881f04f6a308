"""Does a common gain scaling carry one reference's best controllers to another?

Takes fcpd's cold-start prints at one reference from a peer runs file, and scores each
print's final incumbent at another reference by its deployed true cost (bench.truecost),
as it ran and with all four gains multiplied by each factor. If the optimum moves with
F_r along the ray of a common scaling (the gain-scheduling law behind
fcpd.tuner.scaling), one factor brings most prints within 10 % of the target's f*.

    python -m bench.gain_scaling --runs bench/results/peers.jsonl --source 0.2 --target 0.3 \\
        --factors 0.8 0.9 1 1.1 --seeds 20
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from bench.incumbent_gap import PEERS_SCORED, f_star_of
from bench.peers import DEFAULT_RUNS, load
from bench.plants import plant_config
from bench.truecost import TrueCost
from fcpd.loop.gains import Gains
from fcpd.tuner.space import SearchSpace


def scaled_costs(incumbents: Sequence[Sequence[float]], factors: Sequence[float],
                 true_cost: Callable[[Gains], float], high: np.ndarray) -> np.ndarray:
    """``true_cost`` of each incumbent with all its gains × each factor (capped at the
    box's upper bounds ``high``): one row per incumbent, one column per factor."""
    return np.array([[true_cost(Gains(*np.minimum(np.asarray(g) * f, high)))
                      for f in factors] for g in incumbents])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=DEFAULT_RUNS)
    ap.add_argument("--scored", type=Path, default=PEERS_SCORED,
                    help="the peer scoring whose f* the target is scored against")
    ap.add_argument("--plant", default="default")
    ap.add_argument("--source", type=float, required=True, help="F_r of the prints, N")
    ap.add_argument("--target", type=float, required=True, help="F_r to score them at, N")
    ap.add_argument("--factors", type=float, nargs="+", default=[0.8, 0.9, 1.0, 1.1, 1.2])
    ap.add_argument("--seeds", type=int, default=20, help="the first this many prints")
    args = ap.parse_args()
    try:
        f_star = f_star_of(args.scored, args.plant, args.target)
    except LookupError as exc:
        ap.error(f"--scored {exc}")
    prints = sorted((r for r in load(args.runs) if r["method"] == "fcpd"
                     and r["plant"] == args.plant and r["reference_n"] == args.source),
                    key=lambda r: r["seed"])[: args.seeds]
    if not prints:
        ap.error(f"--runs {args.runs}: no fcpd print on {args.plant} at {args.source:g} N")
    cfg = plant_config(args.plant, args.target)
    tc = TrueCost(cfg, args.target)
    t = scaled_costs([r["windows"][-1]["incumbent"] for r in prints], args.factors, tc,
                     SearchSpace(cfg.tuner.bounds, 0.0).high) / f_star
    print(f"{len(prints)} prints at {args.source:g} N, their final incumbents scored at"
          f" {args.target:g} N (f* = {f_star:.4f} N), gains × factor:")
    print("| factor | true cost / f*, median | within 10 % |")
    print("|---|---|---|")
    for j, f in enumerate(args.factors):
        print(f"| {f:g} | {np.median(t[:, j]):.3f} | {np.mean(t[:, j] <= 1.1):.0%} |")


if __name__ == "__main__":
    main()
