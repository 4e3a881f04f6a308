"""RMSE reduction of `fcpd --simulate` over seeds and references (issue acceptance figures).

For each reference and seed it runs the real daemon on virtual time, as
`fcpd --simulate --reference R --windows W --seed S` does, and prints one line per run and a
table of medians and minima.

Run: ``python -m bench.reduction --seeds 10 --references 0.2 0.3 0.4``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import tempfile
from pathlib import Path

from fcpd.config import LogConfig, load_default_config
from fcpd.logs import configure_logging
from fcpd.simulate import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--references", type=float, nargs="+", default=[0.2, 0.3, 0.4])
    ap.add_argument("--windows", type=int, default=60)
    args = ap.parse_args()
    configure_logging(LogConfig(level="warning"))
    base = load_default_config()
    table = {}
    with tempfile.TemporaryDirectory() as tmp:
        for ref in args.references:
            runs = []
            for seed in range(1, args.seeds + 1):
                cfg = base.with_overrides({"control": {"reference_n": ref},
                                           "sim": {"seed": seed, "windows": args.windows}})
                s = asyncio.run(simulate(cfg, Path(tmp)))
                runs.append(s)
                print(json.dumps({k: s[k] for k in ("reference_n", "seed", "initial_rmse_n",
                                                    "best_rmse_n", "reduction_pct",
                                                    "best_window", "wall_s")}), flush=True)
            red = [r["reduction_pct"] for r in runs]
            table[ref] = {
                "initial_rmse_n_median": statistics.median(r["initial_rmse_n"] for r in runs),
                "best_rmse_n_median": statistics.median(r["best_rmse_n"] for r in runs),
                "reduction_pct_median": statistics.median(red),
                "reduction_pct_min": min(red),
                "best_window_median": statistics.median(r["best_window"] for r in runs),
                "wall_s_max": max(r["wall_s"] for r in runs),
            }
    print(f"\n{'F_r':>5} {'initial':>8} {'best':>8} {'red.med':>8} {'red.min':>8} "
          f"{'w*':>5} {'wall max':>9}   ({args.seeds} seeds, {args.windows} windows)")
    for ref, row in table.items():
        print(f"{ref:5.2f} {row['initial_rmse_n_median']:8.4f} {row['best_rmse_n_median']:8.4f}"
              f" {row['reduction_pct_median']:7.1f}% {row['reduction_pct_min']:7.1f}%"
              f" {row['best_window_median']:5.0f} {row['wall_s_max']:8.1f}s")


if __name__ == "__main__":
    main()
