"""Tuner latency and memory: `suggest` (GP fit + EI search) against the number of points.

Each n runs in a fresh subprocess so its peak RSS is its own. The data are a smooth 4-D
function plus noise, like window costs. Times are wall-clock per `suggest` call with the
daemon's settings (2 restarts, 2048 candidates, warm start from the previous fit), in the
daemon's worker configuration (one BLAS thread).

Run: ``python -m bench.tuner_latency`` (``--sizes 20 60 200 500 --repeats 10``).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np


def one_size(n: int, repeats: int) -> dict[str, float]:
    from threadpoolctl import threadpool_limits

    from fcpd.tuner.bo import suggest

    rng = np.random.default_rng(n)
    X = rng.random((n, 4))
    y = np.log(0.03 * (1 + 5 * ((X - 0.4) ** 2).sum(axis=1))) + rng.normal(0, 0.05, n)
    times = []
    theta = None
    with threadpool_limits(1):
        for k in range(repeats):
            t = time.perf_counter()
            s = suggest(X, y, 1e-3, 2048, 2, k, theta)
            times.append(time.perf_counter() - t)
            theta = s.theta
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"n": n, "p50_s": float(np.percentile(times, 50)),
            "p99_s": float(np.percentile(times, 99)), "max_s": max(times), "rss_mb": rss_mb}


def run(sizes: list[int], repeats: int) -> list[dict[str, float]]:
    rows = []
    for n in sizes:
        out = subprocess.run(
            [sys.executable, "-m", "bench.tuner_latency", "--one", str(n), "--repeats",
             str(max(3, repeats if n <= 200 else repeats // 2))],
            check=True, capture_output=True, text=True,
        ).stdout
        rows.append(json.loads(out))
    return rows


def table(rows: list[dict[str, float]]) -> str:
    lines = ["| points n | suggest p50 | p99 | max | peak RSS |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['n']:.0f} | {r['p50_s'] * 1000:.0f} ms | {r['p99_s'] * 1000:.0f} ms |"
                     f" {r['max_s'] * 1000:.0f} ms | {r['rss_mb']:.0f} MB |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 60, 200, 500])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one_size(args.one, args.repeats)))
        return
    print(table(run(args.sizes, args.repeats)))


if __name__ == "__main__":
    main()
