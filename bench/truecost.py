"""The *true expected* RMSE of a gain set, and the reference optimum f*.

A window's RMSE is noisy (sensor noise, drift, the gear ripple's phase, where in the layer
the window starts), so a method's incumbent is scored by the mean RMSE of that controller
over a fixed set of contexts instead of by its one window. A context is a print of its own
(seed 10 000 + c, so never a seed a benchmarked run uses) warmed up and then controlled by
the manual controller for (c + ½)/M of a 60-window print, so the M scored windows start at
points spread over the print: over the layer's phase, and over the sensor's zero drift,
which is a random walk and so moves the true force under a measured F_r as the print goes
on. Every gain set sees the same M contexts (common random numbers), which
makes the estimate a deterministic, fairly smooth function of the gains; it is cached.

*Deployed* cost (the default, ``settle_windows = 1``): at each context the controller takes
over from the manual one, runs one unscored window of its own, and the next window is
scored. That is the RMSE a user gets once the incumbent runs the print, and it still fails
a controller that cannot find the feed level by itself (Ki = 0 keeps the manual
controller's integral, which was mid-swing: 5.3 × f*). With ``settle_windows = 0`` the
scored window is the one right after the switch, so the score is dominated by how fast the
controller recovers from the manual controller's oscillation (measured at 0.3 N, Kp 22.9,
Kd 32.6: Ki = 10 scores 1.86 × f* that way and 0.97 × once settled; docs/benchmarks.md).

f* per plant and reference: the best true cost among all incumbents of all methods, then a
bounded Nelder–Mead refinement of the true cost from the three best distinct ones.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from scipy.optimize import minimize

from bench.fastplant import Lane
from fcpd.config import FcpdConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.space import SearchSpace

CONTEXT_SEED0 = 10_000
N_CONTEXTS = 16


def _key(g: Gains) -> tuple[float, ...]:
    return tuple(round(v, 6) for v in g.as_tuple())


class TrueCost:
    """Noise-averaged window RMSE on one plant at one reference (cached by gains)."""

    def __init__(self, cfg: FcpdConfig, reference_n: float, n_contexts: int = N_CONTEXTS,
                 print_windows: int = 60, settle_windows: int = 1,
                 print_seed: int | None = None) -> None:
        """``print_seed``: every context is a moment of *that* print (the same seed, so the
        same sensor drift path as a benchmarked print of that seed) instead of a print of
        its own: the controller's cost over the print it was tuned in
        (bench.incumbent_gap's in-print oracle)."""
        self.cfg = cfg.with_overrides({"control": {"reference_n": reference_n}})
        self.reference_n = reference_n
        self.space = SearchSpace(cfg.tuner.bounds, 0.0)
        self.settle_windows = settle_windows
        self._bases: list[Lane] = []
        for c in range(n_contexts):
            lane = Lane(self.cfg, CONTEXT_SEED0 + c if print_seed is None else print_seed)
            lane.warmup()
            lane.hold((c + 0.5) / n_contexts * print_windows * lane.duration_s)
            self._bases.append(lane)
        self.cache: dict[tuple[float, ...], float] = {}
        self.evaluations = 0

    def __call__(self, gains: Gains) -> float:
        k = _key(gains)
        v = self.cache.get(k)
        if v is None:
            v = float(np.mean([self._scored(b, gains) for b in self._bases]))
            self.cache[k] = v
            self.evaluations += 1
        return v

    def _scored(self, base: Lane, gains: Gains) -> float:
        lane = base.copy()
        if self.settle_windows:
            lane.hold(self.settle_windows * lane.duration_s, gains)
        return lane.window(gains).rmse_n

    def refine(self, starts: Iterable[Gains], max_evals: int = 150) -> tuple[Gains, float]:
        """Nelder–Mead on the true cost (unit cube, clipped) from each start; the best."""
        best_g, best_v = Gains(0, 0, 0, 0), math.inf
        for g0 in starts:
            def f(z: np.ndarray) -> float:
                return self(self.space.from_unit(np.clip(z, 0.0, 1.0)))

            res = minimize(f, self.space.to_unit(g0), method="Nelder-Mead",
                           options={"maxfev": max_evals, "initial_simplex": None,
                                    "xatol": 1e-3, "fatol": 1e-6})
            g = self.space.from_unit(np.clip(res.x, 0.0, 1.0))
            v = self(g)
            for cand, cv in ((g0, self(g0)), (g, v)):
                if cv < best_v:
                    best_g, best_v = cand, cv
        return best_g, best_v
