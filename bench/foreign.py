"""The tuner on a plant that owes nothing to fcpd's: how its defaults fare off their home.

fcpd's plants (fcpd/hal/sim, and bench.family's variations of it) all follow
docs/plant-model.md, and several defaults were measured on them: the derivative gains' log
scale, the drift model, the integral rule, the incumbent margin. This plant was written for
an outside review of the Python API (2026-12-21) to be unlike them, and is kept here so its
figures can be re-run:

- a second-order force loop with a 4 Hz resonance (ζ 0.2), 12 ms dead time, a 35 Hz
  structural mode, actuator limits [−3, 5], white measurement noise (0.04), a slow input
  disturbance (an Ornstein–Uhlenbeck process, 3 s, 0.15, plus a 0.5 Hz sine) and a square
  wave reference 1 ± 0.25 of period 2.5 s; 1 kHz, 10 s windows;
- a PID with a bumpless, clamped integral term, Kd on the measurement's derivative filtered
  at 3 ms and Kdd on it filtered at 20 ms; the box's gains are scaled so that the optimum
  lies at large derivative gains (f* below), far from fcpd's own;
- ``carry``: a window continues the last one's state and is scored from 1 s in (as a print
  is); its true cost is a window of the controller on its own after one of warm-up.
  ``fresh``: every window starts at rest and is scored whole.

f* (the expected window cost at the best gains) was found by differential evolution on the
cost averaged over 16 realisations, polished by Nelder–Mead and re-scored on 64 others:
``--find-f-star`` repeats it (a few minutes).

    python -m bench.foreign                           # fcpd and random search, both modes
    python -m bench.foreign --methods optuna-tpe skopt-gp bayes-opt   # the peers (9 min)
    python -m bench.foreign --modes fresh --seeds 16 --methods fcpd random \\
        --set derivative_log_knee=0 model_drift=false
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numba import njit
from scipy.signal import lfilter

from bench import methods
from bench.fastplant import WindowResult
from bench.scoring import median_windows
from fcpd.config import FcpdConfig, TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import Tuner

DT_S = 1e-3
WINDOW_N = 10_000
W1_RAD_S, ZETA1, GAIN1 = 2 * math.pi * 4.0, 0.2, 2.0
W2_RAD_S, ZETA2, GAIN2 = 2 * math.pi * 35.0, 0.02, 0.015
DEAD_N = 12  # 12 ms of dead time
TAU_FAST_S, TAU_SLOW_S = 0.003, 0.020
NOISE = 0.04
U_MIN, U_MAX = -3.0, 5.0
REF_MEAN, REF_STEP, REF_PERIOD_S = 1.0, 0.25, 2.5
DIST_TAU_S, DIST_STD, DIST_SINE = 3.0, 0.15, 0.10
SETTLE_N = 1000  # a carried window is scored from 1 s in
# The box's gains times these are the plant's.
SCALE = np.array([0.62 / 38, 13.07 / 42, 0.00983 / 65, 0.02444 / 45])
STATE_N = 8 + DEAD_N
BOX_HIGH = np.array([50.0, 50.0, 100.0, 100.0])
# Measured with --find-f-star (2026-12-21): f* and its gains.
F_STAR = {"carry": (0.09782, (37.22, 42.07, 64.47, 43.80)),
          "fresh": (0.11922, (38.98, 40.19, 67.02, 43.17))}


@njit(cache=True)
def _window(g: np.ndarray, state: np.ndarray, noise: np.ndarray, dist: np.ndarray,
            ref: np.ndarray, settle_n: int) -> tuple[float, np.ndarray]:
    kp, ki, kd, kdd = g[0], g[1], g[2], g[3]
    x, v, integral, f1, f2, ym_prev = state[0], state[1], state[2], state[3], state[4], state[5]
    x2, v2 = state[6], state[7]
    line = state[8:].copy()
    a1 = DT_S / (TAU_FAST_S + DT_S)
    a2 = DT_S / (TAU_SLOW_S + DT_S)
    se, count, n, diverged = 0.0, 0, noise.shape[0], False
    for k in range(n):
        ym = x + x2 + noise[k]
        e = ref[k] - ym
        dy = -(ym - ym_prev) / DT_S
        ym_prev = ym
        f1 += a1 * (dy - f1)
        f2 += a2 * (dy - f2)
        integral = min(max(integral + ki * e * DT_S, U_MIN), U_MAX)
        u = min(max(kp * e + integral + kd * f1 + kdd * f2, U_MIN), U_MAX)
        ud = line[k % DEAD_N]
        line[k % DEAD_N] = u
        v += (W1_RAD_S**2 * (GAIN1 * (ud + dist[k]) - x) - 2 * ZETA1 * W1_RAD_S * v) * DT_S
        x += v * DT_S
        v2 += (W2_RAD_S**2 * (GAIN2 * ud - x2) - 2 * ZETA2 * W2_RAD_S * v2) * DT_S
        x2 += v2 * DT_S
        y = x + x2
        if k >= settle_n:
            se += (ref[k] - y) ** 2
            count += 1
        if abs(y) > 1e3:
            diverged = True
            break
    out = np.empty(STATE_N)
    out[0], out[1], out[2], out[3], out[4], out[5] = x, v, integral, f1, f2, ym_prev
    out[6], out[7] = x2, v2
    for j in range(DEAD_N):  # the delay line, reordered to continue at index 0
        out[8 + j] = line[(n + j) % DEAD_N]
    if diverged:
        return math.inf, out
    return math.sqrt(se / count), out


def _inputs(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t_s = np.arange(WINDOW_N) * DT_S
    noise = rng.normal(0.0, NOISE, WINDOW_N)
    a = math.exp(-DT_S / DIST_TAU_S)
    z = rng.normal(0.0, DIST_STD * math.sqrt(1 - a * a), WINDOW_N)
    z[0] += a * rng.normal(0.0, DIST_STD)
    dist = lfilter([1.0], [1.0, -a], z) + DIST_SINE * np.sin(
        2 * math.pi * 0.5 * t_s + rng.uniform(0, 2 * math.pi))
    phase_s = rng.uniform(0, REF_PERIOD_S)
    ref = REF_MEAN + REF_STEP * np.where(((t_s + phase_s) % REF_PERIOD_S)
                                         < REF_PERIOD_S / 2, 1.0, -1.0)
    return noise, dist, ref


def run_window(gains: Sequence[float] | np.ndarray, state: np.ndarray | None,
               rng: np.random.Generator, mode: str) -> tuple[float, np.ndarray]:
    """One window's RMSE (inf if it diverged) and the state it ends in."""
    g = np.asarray(gains, float) * SCALE
    noise, dist, ref = _inputs(rng)
    if mode == "fresh":
        return _window(g, np.zeros(STATE_N), noise, dist, ref, 0)
    start = np.zeros(STATE_N) if state is None else state
    return _window(g, start, noise, dist, ref, SETTLE_N)


def true_cost(gains: Sequence[float] | np.ndarray, mode: str, m: int = 64,
              seed: int = 999) -> float:
    """The expected window cost, over ``m`` realisations (the same for every gain set)."""
    rng = np.random.default_rng(seed)
    total = 0.0
    for _ in range(m):
        if mode == "fresh":
            cost, _ = run_window(gains, None, rng, "fresh")
        else:  # one warm-up window on its own, then the scored one
            _, state = run_window(gains, None, rng, "fresh")
            cost, _ = run_window(gains, state, rng, "carry")
        if not math.isfinite(cost):
            return math.inf
        total += cost
    return total / m


# The peers of the peer benchmark (bench.methods), as a user would script them: the same
# box and first controller as fcpd's defaults, ln(RMSE) as their cost, and the best
# window seen as their incumbent. A window that diverged is told as this RMSE (as
# find_f_star scores it): ln of an infinite cost breaks their models.
PEERS = ("optuna-tpe", "skopt-gp", "bayes-opt")
DIVERGED_COST = 10.0


def _window_result(rmse: float) -> WindowResult:
    nan = math.nan
    return WindowResult(rmse_n=rmse, max_abs_error_n=nan, force_max_n=nan, mean_error_n=nan)


def _run(mode: str, seed: int, windows_n: int, ask: Callable[[], tuple[float, ...]],
         learn: Callable[[tuple[float, ...], float], tuple[float, ...] | None]
         ) -> list[float]:
    """The windows of one run: ``ask`` the gains, run the window (the harness restarts a
    plant that blew up), ``learn`` its cost, which returns the incumbent (None before
    there is one); the incumbent's true cost after each window (inf without one)."""
    true: dict[tuple[float, ...], float] = {}
    state = np.zeros(STATE_N)
    out: list[float] = []
    for w in range(windows_n):
        g = ask()
        cost, state = run_window(g, state, np.random.default_rng([seed, w]), mode)
        if not math.isfinite(cost):
            state = np.zeros(STATE_N)
        incumbent = learn(g, cost)
        if incumbent is None:
            out.append(math.inf)
            continue
        key = tuple(round(v, 9) for v in incumbent)
        if key not in true:
            true[key] = true_cost(key, mode)
        out.append(true[key])
    return out


def tune_peer(mode: str, method: str, seed: int, windows_n: int) -> list[float]:
    """:func:`tune` for a peer of :data:`PEERS`."""
    peer = methods.make(method, FcpdConfig(), seed)
    assert not isinstance(peer, methods.RelayAutotune | methods.FcpdRelay)

    def learn(g: tuple[float, ...], cost: float) -> tuple[float, ...]:
        peer.tell(Gains(*g), _window_result(cost if math.isfinite(cost) else DIVERGED_COST))
        return peer.incumbent().as_tuple()

    return _run(mode, seed, windows_n, lambda: peer.ask().as_tuple(), learn)


def tune(mode: str, method: str, seed: int, windows_n: int,
         overrides: dict[str, Any]) -> list[float]:
    """One run: the incumbent's true cost after each window (inf before there is one)."""
    if method in PEERS:
        return tune_peer(mode, method, seed, windows_n)
    if method == "random":
        rng = np.random.default_rng(10_000 + seed)
        best_seen: list[tuple[float, tuple[float, ...]]] = []

        def keep_best(g: tuple[float, ...], cost: float) -> tuple[float, ...] | None:
            if cost < (best_seen[0][0] if best_seen else math.inf):
                best_seen[:] = [(cost, g)]
            return best_seen[0][1] if best_seen else None

        return _run(mode, seed, windows_n,
                    lambda: tuple(float(v) for v in rng.uniform(0.0, BOX_HIGH)), keep_best)
    tuner = Tuner(TunerConfig(**overrides), seed=seed)

    def tell(g: tuple[float, ...], cost: float) -> tuple[float, ...] | None:
        tuner.tell(Gains(*g), cost)
        best = tuner.best()
        return None if best is None else best.gains.as_tuple()

    return _run(mode, seed, windows_n, lambda: tuner.ask().as_tuple(), tell)


def settled(ratios: Sequence[float], band: float = 0.10) -> int:
    """The first window from which the incumbent stays within ``band`` of f*; len + 1 if
    it never does."""
    for i in range(len(ratios)):
        if all(r <= 1 + band for r in ratios[i:]):
            return i + 1
    return len(ratios) + 1


def summary(runs: list[list[float]], f_star: float, windows_n: int) -> str:
    ratios = [[c / f_star for c in r] for r in runs]
    w = np.array([settled(r) for r in ratios])
    end = np.array([r[-1] - 1 for r in ratios])
    at20 = np.array([r[min(19, windows_n - 1)] - 1 for r in ratios])

    def shown(v: float) -> str:
        return f"> {windows_n}" if v > windows_n else f"{v:g}"

    return (f"to 10 %: median {shown(median_windows(w, windows_n))}, P90"
            f" {shown(float(np.percentile(w, 90, method='higher')))}; regret at"
            f" {windows_n}: median {100 * np.median(end):.1f} % (max {100 * end.max():.0f}"
            f" %); at 20: median {100 * np.median(at20):.1f} %")


def find_f_star(mode: str) -> tuple[float, np.ndarray]:
    from scipy.optimize import differential_evolution, minimize

    bounds = [(0.0, float(hi)) for hi in BOX_HIGH]

    def cost(x: np.ndarray) -> float:
        c = true_cost(x, mode, m=16, seed=12345)
        return c if math.isfinite(c) else 10.0

    best: tuple[float, np.ndarray] | None = None
    for s in (1, 2):
        r = differential_evolution(cost, bounds, seed=s, maxiter=60, popsize=12, tol=1e-7,
                                   polish=False)
        p = minimize(cost, r.x, method="Nelder-Mead", bounds=bounds,
                     options={"xatol": 1e-3, "fatol": 1e-7, "maxfev": 400})
        if best is None or p.fun < best[0]:
            best = (float(p.fun), p.x)
    assert best is not None
    return true_cost(best[1], mode), best[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modes", nargs="+", default=["carry", "fresh"],
                    choices=["carry", "fresh"])
    ap.add_argument("--methods", nargs="+", default=["fcpd", "random"],
                    choices=["fcpd", "random", *PEERS])
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--windows", type=int, default=40)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON",
                    help="[tuner] settings for fcpd, e.g. derivative_log_knee=0")
    ap.add_argument("--find-f-star", action="store_true")
    args = ap.parse_args(argv)
    if args.find_f_star:
        for mode in args.modes:
            f, x = find_f_star(mode)
            print(f"{mode}: f* {f:.5f} at {np.round(x, 2).tolist()}")
        return 0
    try:
        overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
        TunerConfig(**overrides)
    except (ValueError, TypeError) as exc:
        print(f"--set: {exc}", file=sys.stderr)
        return 2
    for mode in args.modes:
        f_star = F_STAR[mode][0]
        for method in args.methods:
            runs = [tune(mode, method, s, args.windows, overrides if method == "fcpd" else {})
                    for s in range(1, args.seeds + 1)]
            label = method + (f" {' '.join(args.set)}" if method == "fcpd" and args.set else "")
            print(f"{mode:5s} {label}: {summary(runs, f_star, args.windows)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
