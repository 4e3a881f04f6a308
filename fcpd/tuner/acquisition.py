"""Expected improvement for minimisation, and its maximisation over the unit cube."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree
from scipy.special import ndtr

from fcpd.tuner.gp import FittedGp
from fcpd.tuner.integral import NO_RULE, IntegralRule

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


def expected_improvement(
    mean: np.ndarray, std: np.ndarray, best: float, xi: float
) -> np.ndarray:
    """EI of a minimisation: E[max(best − f(x) − ξ, 0)] under f(x) ~ N(mean, std²)."""
    imp = best - mean - xi
    z = imp / std
    ei: np.ndarray = imp * ndtr(z) + std * _INV_SQRT_2PI * np.exp(-0.5 * z * z)
    return ei


def _lift(x: np.ndarray, context: np.ndarray | None) -> np.ndarray:
    """Append the fixed context columns (the reference force, in transfer mode)."""
    if context is None:
        return x
    return np.hstack([x, np.broadcast_to(context, (len(x), len(context)))])


def maximise_ei(
    model: FittedGp,
    best: float,
    xi: float,
    rng: np.random.Generator,
    n_candidates: int,
    anchors: np.ndarray,
    n_polish: int = 5,
    context: np.ndarray | None = None,
    rule: IntegralRule = NO_RULE,
    trust: tuple[np.ndarray, float] | None = None,
) -> tuple[np.ndarray, float]:
    """Return the point of [0, 1]^d that obeys ``rule`` with the largest EI, and that EI.

    Random candidates cover the cube, a Gaussian cloud around ``anchors`` (the best points
    so far) covers the basin EI usually prefers; the best few are polished with L-BFGS-B.
    ``context`` holds input columns that are fixed, not searched (the current reference
    force); the model sees them appended to every candidate. Every point is lifted onto
    ``rule`` (Ki raised to its floor) before it is scored, so the search stays where a
    window can judge the controller (fcpd.tuner.integral). ``trust`` = (tried rows, radius):
    only points within ``radius`` of a tried row count (:func:`within`), the anchors'
    cloud always has some; without one inside, the whole cube does.
    """
    dim = anchors.shape[1]
    uniform = rng.random((n_candidates, dim))
    local = anchors[rng.integers(0, len(anchors), n_candidates // 4)]
    local = np.clip(local + rng.normal(0.0, 0.05, local.shape), 0.0, 1.0)
    cand = rule.lift(np.vstack([uniform, local]))
    mean, std = model.predict(_lift(cand, context))
    ei = expected_improvement(mean, std, best, xi)
    if trust is not None:
        inside = within(cand, *trust)
        if inside.any():
            ei = np.where(inside, ei, -np.inf)
        else:
            trust = None
    order = np.argsort(-ei)[:n_polish]

    def neg_ei(x: np.ndarray) -> float:
        m, s = model.predict(_lift(rule.lift(x.reshape(1, -1)), context))
        return -float(expected_improvement(m, s, best, xi)[0])

    best_x, best_ei = cand[order[0]], float(ei[order[0]])
    for i in order:
        res = minimize(
            neg_ei, cand[i], method="L-BFGS-B", bounds=[(0.0, 1.0)] * dim,
            options={"maxiter": 50},
        )
        x = rule.lift(np.clip(res.x, 0.0, 1.0).reshape(1, -1))
        if -res.fun > best_ei and (trust is None or within(x, *trust)[0]):
            best_x, best_ei = x[0], float(-res.fun)
    return best_x, best_ei


def within(points: np.ndarray, tried: np.ndarray, radius: float) -> np.ndarray:
    """Whether each row of ``points`` lies within ``radius`` (Euclidean) of a row of
    ``tried``: the trust region of transfer learning's search."""
    # A k-d tree: the candidates x tried distance matrix would be 2560 x 650 at n = 500.
    dist, _ = cKDTree(tried).query(points, k=1, distance_upper_bound=radius)
    inside: np.ndarray = np.isfinite(dist)
    return inside


def pareto_pick(
    model: FittedGp,
    rng: np.random.Generator,
    n_candidates: int,
    dim: int,
    context: np.ndarray | None = None,
    rule: IntegralRule = NO_RULE,
) -> np.ndarray:
    """An exploration step: a random point of the (low mean, high std) Pareto front.

    The ε-greedy "ε-PF" of De Ath et al. (2021, "Greed is good: exploration and
    exploitation trade-offs in Bayesian optimisation"): among random candidates (lifted onto
    ``rule``), keep those no other candidate beats on both the posterior mean and the
    posterior std, and take one of them at random. Each is a best trade-off for some
    weight of exploration, so the step explores without wandering into places the model
    already knows to be bad.
    """
    cand = rule.lift(rng.random((n_candidates, dim)))
    mean, std = model.predict(_lift(cand, context))
    front = pareto_front(mean, std)
    out: np.ndarray = cand[front[int(rng.integers(0, len(front)))]]
    return out


def pareto_front(mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Indices of the points no other point beats on both a lower mean and a higher std
    (ordered by mean)."""
    order = np.lexsort((-std, mean))  # by mean, ties by larger std first
    front, best_std = [], -np.inf
    for i in order:
        if std[i] > best_std:  # more uncertain than every point with a lower mean
            front.append(int(i))
            best_std = float(std[i])
    return np.array(front, dtype=int)
