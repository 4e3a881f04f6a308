"""Tuner latency and memory: `suggest` (GP fit + EI search) against the number of points.

Each n runs in a fresh subprocess so its peak RSS is its own. The data are a smooth 4-D
function plus noise, like window costs. Times are wall-clock per `suggest` call with the
daemon's settings (2 restarts, 2048 candidates, warm start from the previous fit), in the
daemon's worker configuration (one BLAS thread).

Modes (``--mode``): ``cold`` is a print tuned on its own with the daemon's defaults: the
gains plus the window's time as GP inputs (``model_drift``) and the integral rule, which is
what a long ``fcpd run`` print reaches at n = 200–500 windows, with the exploration steps,
the length-scale prior and the drift interaction, warm-started from one untimed fit as a
print that has reached n windows is; ``transfer`` is the gains plus
the reference with n − 20 rows from earlier prints and 20 of this print's own (the rank
guard on); ``plain`` is the gains alone, no rule (the figure before the drift model).

Run: ``python -m bench.tuner_latency`` (``--sizes 20 60 200 500 --repeats 10 --mode cold``).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np


def one_size(n: int, repeats: int, mode: str = "cold") -> dict[str, float]:
    from threadpoolctl import threadpool_limits

    from fcpd.config import TunerConfig
    from fcpd.tuner.bo import Tuner, restarts_for, suggest
    from fcpd.tuner.integral import NO_RULE
    from fcpd.tuner.space import SearchSpace

    rng = np.random.default_rng(n)
    X = rng.random((n, 4))
    y = np.log(0.03 * (1 + 5 * ((X - 0.4) ** 2).sum(axis=1))) + rng.normal(0, 0.05, n)
    cfg = TunerConfig()
    rule = Tuner(cfg, seed=0).rule
    context: np.ndarray | None = None
    n_own: int | None = None
    time_aware = mode == "cold"
    if mode == "cold":
        X = np.column_stack([rule.lift(X), np.arange(n) / 60.0])  # the window's time
        context = np.array([n / 60.0])
    elif mode == "transfer":
        X = np.column_stack([X, rng.choice([0.04, 0.06, 0.08], n)])  # F_r / 5 N
        context, n_own = np.array([0.06]), min(20, n - 1)
    times = []
    theta = prior_theta = judge_theta = None
    cold = mode == "cold"
    # Transfer: the gain scaling's choice of exponent, as the daemon runs it.
    scaling = (SearchSpace(cfg.bounds, cfg.derivative_log_knee)
               if mode == "transfer" and cfg.transfer_gain_scaling else None)
    exponent = 0.0
    with threadpool_limits(1):
        if cold:
            # A print that has reached n windows has fitted the GP before: one untimed call
            # gives the warm start the daemon has (a transfer print's first call has none,
            # and is timed).
            warm = suggest(X, y, 1e-3, 2048, cfg.n_restarts, 0, None, context, n_own,
                           "rank", None, rule, time_aware,
                           drift_interaction=cfg.drift_interaction,
                           judge_drift_interaction=cfg.judge_drift_interaction)
            theta, judge_theta = warm.theta, warm.judge_theta
        for k in range(repeats):
            t = time.perf_counter()
            # The daemon's restarts: only up to restarts_until_n rows (own and earlier
            # prints'), or on the first fit, which has nothing to warm-start from.
            n_restarts = restarts_for(cfg, n, theta is not None)
            s = suggest(X, y, 1e-3, 2048, n_restarts, k, theta, context, n_own, "rank",
                        prior_theta,
                        rule if mode != "plain" else NO_RULE,
                        time_aware,
                        # The daemon's cold-start settings (transfer: none of them apply).
                        cfg.explore_probability if cold else 0.0,
                        cfg.length_scale_prior and cold,
                        cfg.drift_interaction and cold,
                        # ... and its judgement (the judge's own fit, if it has one).
                        incumbent_margin=cfg.incumbent_margin,
                        judge_noise_floor=cfg.judge_noise_floor,
                        judge_drift_interaction=cfg.judge_drift_interaction,
                        judge_warm_theta=judge_theta,
                        trust_radius=cfg.transfer_trust_radius if mode == "transfer" else 0.0,
                        scaling_space=scaling, scale_exponent=exponent)
            times.append(time.perf_counter() - t)
            theta, prior_theta, exponent = s.theta, s.prior_theta, s.scale_exponent
            judge_theta = s.judge_theta if s.judge_theta is not None else judge_theta
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"n": n, "p50_s": float(np.percentile(times, 50)),
            "p99_s": float(np.percentile(times, 99)), "max_s": max(times), "rss_mb": rss_mb}


def run(sizes: list[int], repeats: int, mode: str) -> list[dict[str, float]]:
    rows = []
    for n in sizes:
        out = subprocess.run(
            [sys.executable, "-m", "bench.tuner_latency", "--one", str(n), "--repeats",
             str(max(3, repeats if n <= 200 else repeats // 2)), "--mode", mode],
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
    ap.add_argument("--mode", choices=("cold", "transfer", "plain"), default="cold")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one_size(args.one, args.repeats, args.mode)))
        return
    print(f"mode: {args.mode}")
    print(table(run(args.sizes, args.repeats, args.mode)))


if __name__ == "__main__":
    main()
