"""What the log scale on the derivative gains costs where it is the wrong assumption.

The log scale (``derivative_log_knee``, fcpd.tuner.space) gives small Kd and Kdd more of
the GP's cube. This tunes synthetic bowls that are quadratic on the *linear* scale (the
shape of tests/test_transfer.py's family: cost = 1 + 20 |x − c|² on the linear unit cube,
2 % log-normal window noise, no drift, no inherited integral term, so the integral rule is
off), with the bowl's centre c at low, middle and high derivative gains, for 20 windows
from the default cold start, with and without the log scale. The figure is the
incumbent's true cost over the optimum after the last window: per seed, then the median.

    python -m bench.warp_price                  # seeds 1-10, knees 0 and 0.1
    python -m bench.warp_price --knees 0 0.1 0.025 --windows 30
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from fcpd.config import TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import Tuner
from fcpd.tuner.space import SearchSpace

# (Kp, Ki, Kd, Kdd) on the linear unit cube of the default box.
CENTRES: dict[str, tuple[float, float, float, float]] = {
    "low derivatives (Kd 5, Kdd 0)": (0.5, 0.4, 0.05, 0.0),
    "middle (Kd 30, Kdd 10)": (0.5, 0.6, 0.3, 0.1),
    "high derivatives (Kd 70, Kdd 60)": (0.4, 0.6, 0.7, 0.6),
}
LINEAR = SearchSpace(TunerConfig().bounds, 0.0)


def true_cost(gains: Gains, centre: np.ndarray) -> float:
    x = LINEAR.to_unit(gains)
    return 1.0 + 20.0 * float(np.sum((x - centre) ** 2))


def final_ratio(knee: float, centre: np.ndarray, seed: int, windows: int) -> float:
    """The incumbent's true cost over the optimum (1.0) after ``windows`` windows."""
    cfg = TunerConfig(min_ki_fraction=0.0, integral_time_max_s=None, initial="random",
                      derivative_log_knee=knee)
    tuner = Tuner(cfg, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(windows):
        g = tuner.ask()
        tuner.tell(g, true_cost(g, centre) * math.exp(rng.normal(0.0, 0.02)))
    best = tuner.best()
    assert best is not None
    return true_cost(best.gains, centre)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--windows", type=int, default=20)
    ap.add_argument("--knees", type=float, nargs="+", default=[0.0, 0.1])
    args = ap.parse_args()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        for name, c in CENTRES.items():
            for knee in args.knees:
                r = [final_ratio(knee, np.array(c), s, args.windows)
                     for s in range(1, args.seeds + 1)]
                print(f"{name}, knee {knee:g}: median {float(np.median(r)):.3f},"
                      f" worst {max(r):.3f} ({', '.join(f'{v:.2f}' for v in r)})", flush=True)


if __name__ == "__main__":
    main()
