"""The guard against negative transfer: how much to trust earlier prints' trials.

Earlier prints (other references, other printers) enter the GP as extra rows. When they
describe a different process (another plant, a worn nozzle, a mislabelled material) they
pull the model, and with it EI and the incumbent, to the wrong place. The guard looks at
this print's own windows and decides a weight w ∈ [0, 1] for the prior rows:

* ``"rank"`` (RGPE-style, after Feurer et al. 2018): does the prior rank this print's own
  windows better than this print's own data does? The prior's ranking loss is the share of
  discordant pairs between its posterior mean and the observed costs; the own model's is the
  same for its leave-one-out means (closed form for a GP). ``w`` is the share of bootstrap
  resamples of the own windows in which the prior's loss is the lower (ties count half).
* ``"calibration"``: are this print's own windows no worse than the prior predicts,
  within its own stated uncertainty? The sum of squared standardised excesses (own cost
  above the prior-only GP's mean, over its latent std and noise; a window cheaper than
  predicted adds nothing) is compared with the 99 % quantile of χ² with n_own degrees of
  freedom, a conservative bound for the one-sided sum; above it, w = 0 (and the tuner
  drops the prior for the rest of the print and falls back to the cold start's
  space-filling design), else 1.
* ``"none"``: always 1.

``w`` = 1 keeps the joint model; 0 < w < 1 adds a noise variance ``σ_n² (1/w − 1)`` to the
prior rows, so they still shape the model but this print's windows outweigh them; ``w``
below ``MIN_WEIGHT`` drops them. Before ``MIN_OWN`` own windows there is nothing to judge
by, and the prior is trusted (the zero-shot window relies on it).

The prior-only GP has hyperparameters fitted to the earlier prints alone (once per print,
kept by the tuner); the joint fit would absorb a conflict into a larger noise and so
hide it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.linalg import cho_solve
from scipy.stats import chi2

from fcpd.tuner.gp import FittedGp, condition

GuardKind = Literal["rank", "calibration", "none"]

# Own windows needed before judging: a ranking needs a few pairs; a calibration test can
# reject on one window.
MIN_OWN = {"rank": 3, "calibration": 1, "none": 0}
MIN_WEIGHT = 0.05
N_BOOTSTRAP = 64
CALIBRATION_QUANTILE = 0.99


def _discordant(pred: np.ndarray, y: np.ndarray, idx: np.ndarray) -> float:
    """Share of pairs (over the rows ``idx``) that ``pred`` orders unlike ``y``."""
    p, t = pred[idx], y[idx]
    dp = p[:, None] < p[None, :]
    dt = t[:, None] < t[None, :]
    # Pairs with distinct observed costs only (a resample repeats rows).
    valid = t[:, None] != t[None, :]
    n = int(valid.sum())
    return float(((dp != dt) & valid).sum()) / n if n else 0.0


def loo_means(model: FittedGp) -> np.ndarray:
    """Leave-one-out posterior means at the training rows (Rasmussen & Williams 5.12)."""
    gp = model.gp
    k_inv = cho_solve((gp.L_, True), np.eye(len(gp.L_)))
    y_n = gp.y_train_
    loo = y_n - gp.alpha_ / np.diag(k_inv)
    out: np.ndarray = loo * model.y_std + model.y_mean
    return out


def prior_weight(
    prior: FittedGp, joint: FittedGp, X_own: np.ndarray, y_own: np.ndarray,
    kind: GuardKind, seed: int,
) -> float:
    """The weight of the prior rows given this print's own rows (see the module doc).

    ``prior`` is the GP of the earlier prints alone, with hyperparameters fitted to them
    alone: the joint fit would absorb a conflict into a larger noise and so hide it.
    """
    n_own = len(y_own)
    if kind == "none" or n_own < MIN_OWN[kind]:
        return 1.0
    mu_p, sd_p = prior.predict(X_own)
    if kind == "calibration":
        # One-sided: only windows that cost more than the prior predicted count against
        # it. A print that does better than the earlier prints promised is not being
        # misled (a consistent prior at 0.3 N, zero-shot window 16 % under its prediction
        # three times, was rejected by the two-sided test: tests/test_transfer.py).
        excess = np.maximum(y_own - mu_p, 0.0)
        z2 = excess**2 / (sd_p**2 + prior.noise_std**2)
        return 0.0 if float(z2.sum()) > chi2.ppf(CALIBRATION_QUANTILE, n_own) else 1.0
    own = condition(X_own, y_own, joint)
    mu_o = loo_means(own)
    rng = np.random.default_rng(seed)
    wins = 0.0
    for _ in range(N_BOOTSTRAP):
        idx = rng.integers(0, n_own, n_own)
        lp, lo = _discordant(mu_p, y_own, idx), _discordant(mu_o, y_own, idx)
        wins += 1.0 if lp < lo else 0.5 if lp == lo else 0.0
    return wins / N_BOOTSTRAP


def guarded_model(
    joint: FittedGp, prior: FittedGp | None, X: np.ndarray, y: np.ndarray, n_own: int,
    kind: GuardKind, seed: int,
) -> tuple[FittedGp, float]:
    """The model EI and the incumbent use: the joint one, re-weighted or without the prior.

    Returns it with the prior's weight. The own-only model keeps the joint fit's
    hyperparameters (the prior's rows helped fit the length scales even when their values
    mislead).
    """
    n_prior = len(X) - n_own
    if prior is None or n_prior == 0:
        return joint, 1.0
    w = prior_weight(prior, joint, X[n_prior:], y[n_prior:], kind, seed)
    if w >= 1.0:
        return joint, 1.0
    if w < MIN_WEIGHT:
        return condition(X[n_prior:], y[n_prior:], joint), w
    noise = float(joint.gp.kernel_.k2.noise_level)
    extra = np.concatenate([np.full(n_prior, noise * (1.0 / w - 1.0)), np.zeros(n_own)])
    return condition(X, y, joint, extra), w
