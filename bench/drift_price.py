"""What the drift model costs on a task that does not drift.

The synthetic bowl of tests/test_transfer.py (0.2 N, its optimum at a known point, 2 %
log-normal window noise, no drift and no inherited integral term, so the integral rule is
off) is tuned for 20 windows with the drift model and its interaction (the default), with
the additive drift model alone, and without a drift model; the figure is the incumbent's
true cost over the optimum after window 20, per seed and its median.

    python -m bench.drift_price            # seeds 1-6
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path
from typing import Any

import numpy as np

from fcpd.config import TunerConfig
from fcpd.tuner.bo import Tuner

# The synthetic family lives with its tests.
_spec = importlib.util.spec_from_file_location(
    "test_transfer", Path(__file__).resolve().parent.parent / "tests" / "test_transfer.py")
assert _spec is not None and _spec.loader is not None
bowl: Any = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bowl)

VARIANTS: dict[str, dict[str, Any]] = {
    "drift model + interaction (default)": {},
    "additive drift model": {"drift_interaction": False},
    "no drift model": {"model_drift": False},
}


def final_ratio(overrides: dict[str, Any], seed: int, windows: int = 20,
                reference_n: float = 0.2) -> float:
    # The bowl is quadratic on the linear scale (the log-scaled derivatives' price on it is
    # bench/warp_price.py's): linear here, so this measures the drift model alone.
    tuner = Tuner(TunerConfig(min_ki_fraction=0.0, integral_time_max_s=None,
                              derivative_log_knee=0.0, **overrides), seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(windows):
        g = tuner.ask()
        tuner.tell(g, bowl.rmse(g, reference_n, rng))
    best = tuner.best()
    assert best is not None
    return float(bowl.true_rmse(best.gains, reference_n)) / (0.1 * reference_n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=6)
    args = ap.parse_args()
    for name, overrides in VARIANTS.items():
        ratios = [final_ratio(overrides, s) for s in range(1, args.seeds + 1)]
        print(f"{name}: {', '.join(f'{r:.2f}' for r in ratios)};"
              f" median {float(np.median(ratios)):.2f}", flush=True)


if __name__ == "__main__":
    main()
