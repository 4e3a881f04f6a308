"""What a controller costs in the rest of *one* recorded print, against its true cost.

bench.truecost scores a controller by its mean RMSE over 16 other prints' contexts: what
it costs wherever a user deploys it next. The tuner sees only its own print. To tell a
judge that chose badly from a controller that is good here and fragile elsewhere, this
replays a recorded fcpd print (bench.peers runs file) on its own simulated print: every
window up to ``--at`` deploys the recorded gains (the replay checks that each window
reproduces the recorded RMSE, so the state is the print's). From that state each given
controller then runs every remaining window, on its own copy of the print, and its mean
RMSE there is printed beside its true cost, both ÷ f\\*. Always compared: the incumbent
when window ``--at`` (counted from 0) began, and the print's last incumbent.

    python -m bench.inprint --runs bench/results/base/runs.jsonl --reference 0.3 \\
        --seed 2 --at 31 --f-star 0.0284 --gains 21.9,14.7,35.1,0
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

from bench.fastplant import Lane
from bench.peers import load
from bench.plants import plant_config
from bench.truecost import TrueCost
from fcpd.config import FcpdConfig
from fcpd.loop.gains import Gains


def state_at(record: dict[str, Any], cfg: FcpdConfig, at: int, rel_tol: float = 1e-9) -> Lane:
    """The simulated print of ``record`` after its first ``at`` windows, each deploying the
    recorded gains; ValueError if a replayed window's RMSE is not the recorded one (the
    runs file was made with another plant or another fcpd)."""
    windows = record["windows"]
    if not 0 < at < len(windows):
        raise ValueError(f"--at must be within 1..{len(windows) - 1}, got {at}")
    lane = Lane(cfg, int(record["seed"]))
    lane.warmup()
    for i, w in enumerate(windows[:at]):
        got = lane.window(Gains(*w["gains"])).rmse_n
        if not math.isclose(got, w["rmse_n"], rel_tol=rel_tol):
            raise ValueError(f"seed {record['seed']} window {i}: replayed RMSE {got:.6g} N,"
                             f" recorded {w['rmse_n']:.6g} N: not this plant's print")
    return lane


def rest_of_print(lane: Lane, gains: Gains, windows: int) -> list[float]:
    """RMSE (N) of each of ``windows`` windows run by ``gains`` from a copy of ``lane``."""
    run = lane.copy()
    return [run.window(gains).rmse_n for _ in range(windows)]


def parse_gains(text: str) -> Gains:
    """``"Kp,Ki,Kd,Kdd"`` as gains; a clear error for anything else."""
    parts = text.split(",")
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"gains need four comma-separated numbers: {text!r}")
    try:
        return Gains(*(float(p) for p in parts))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"gains {text!r}: {exc}") from exc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--method", default="fcpd")
    ap.add_argument("--plant", default="default")
    ap.add_argument("--reference", type=float, required=True)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--at", type=int, required=True,
                    help="the first window run by the compared controllers (from 0)")
    ap.add_argument("--f-star", type=float, required=True, help="N (BENCHMARKS.md)")
    ap.add_argument("--gains", type=parse_gains, nargs="*", default=[],
                    metavar="KP,KI,KD,KDD", help="controllers to compare with the incumbent")
    a = ap.parse_args()
    records = [r for r in load(a.runs) if r["method"] == a.method and r["plant"] == a.plant
               and r["reference_n"] == a.reference and r["seed"] == a.seed]
    if not records:
        raise SystemExit(f"{a.runs}: no {a.method} run of seed {a.seed} on the {a.plant}"
                         f" plant at {a.reference:g} N")
    record = records[0]
    cfg = plant_config(a.plant, a.reference)
    try:
        lane = state_at(record, cfg, a.at)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    remaining = len(record["windows"]) - a.at
    true_cost = TrueCost(cfg, a.reference)
    print(f"seed {a.seed}, {a.plant} {a.reference:g} N, windows {a.at}-"
          f"{len(record['windows']) - 1} (÷ f* = {a.f_star:g} N):")
    rows = [("incumbent then", Gains(*record["windows"][a.at - 1]["incumbent"])),
            ("last incumbent", Gains(*record["windows"][-1]["incumbent"]))]
    for name, g in rows + [("", g) for g in a.gains]:
        rest = np.array(rest_of_print(lane, g, remaining)) / a.f_star
        print(f"  {name:14s} ({', '.join(f'{v:.1f}' for v in g.as_tuple())}): rest of this"
              f" print {rest.mean():.2f}, true cost {true_cost(g) / a.f_star:.2f}")


if __name__ == "__main__":
    main()
