"""Gain scaling between references: carry earlier prints' controllers to this one.

A change of reference force moves the extruder's operating point, and with it the plant's
gain from feed to force (a filament column and a melt that stiffen, or soften, under
load). For a loop whose plant gain changes by a factor k while its dynamics otherwise
stay, the controller that did best before does the same with all its gains divided by k:
the optimum moves along the ray of a *common* scaling of Kp, Ki, Kd and Kdd. That is the
gain-scheduling law, not a fact about fcpd's simulated plant; whether a machine follows
it, and in which direction its gains move, this print's windows decide.

The model: gains g that ran at F_row behave at F_now as g · (F_now / F_row)^p would, one
exponent p for all four gains. The earlier prints' rows enter the GP with their gains so
scaled (this print's own rows, at F_now, keep theirs). p is chosen on a grid, after each
own window, as the value under which the earlier prints' own model best predicts this
print's windows (:func:`predictive_score`), with a normal prior on p of std
``EXPONENT_PRIOR_STD``. p = 0 is the paper's joint model, and any other value must beat
it by ``MIN_SCORE_GAIN``, the 95 % point of a likelihood-ratio test for one parameter.
Before the first own window p is 0: earlier prints alone do not show how their optimum
moves to a reference none of them ran (docs/tuner.md, "Gain scaling").
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_solve, cholesky, solve_triangular

from fcpd.tuner.gp import FittedGp
from fcpd.tuner.negtransfer import loo_means
from fcpd.tuner.space import SearchSpace

# Exponents tried. |p| = 1 is a plant gain proportional to the force; between 0.2 and
# 0.3 N a step of 0.125 moves the gains by 5 %, less than a window can tell apart.
EXPONENT_GRID = tuple(float(p) for p in np.round(np.arange(-1.0, 1.0 + 1e-9, 0.125), 3))
# The prior on p: most of its mass within |p| <= 1 (a plant gain at most proportional to
# the force), and with one own window, whose cost either direction of scaling may explain,
# a preference for the smaller move.
EXPONENT_PRIOR_STD = 0.5
# The diagonal jitter fcpd.tuner.gp.condition gives a posterior (scikit-learn's alpha).
CONDITION_JITTER = 1e-10
# Half the 95 % quantile of chi-squared with one degree of freedom (3.84 / 2).
MIN_SCORE_GAIN = 1.92


def scaled_rows(X: np.ndarray, n_prior: int, space: SearchSpace, exponent: float,
                reference_now: float) -> np.ndarray:
    """``X`` (the gains' unit-cube columns, then the reference as the last column, as the
    GP sees them) with the gains of its first ``n_prior`` rows (earlier prints) carried
    to ``reference_now`` (the last column's units) by (F_now / F_row)^``exponent``. Rows
    at F_now, and every row with an exponent of 0, are unchanged."""
    if exponent == 0.0 or n_prior == 0:
        return X
    out = np.array(X, dtype=float)
    gains_cols = out.shape[1] - 1
    with np.errstate(divide="ignore"):
        factor = (reference_now / out[:n_prior, -1]) ** exponent
    rows = np.flatnonzero(np.isfinite(factor) & (factor != 1.0))
    if len(rows):
        out[rows, :gains_cols] = space.scale_unit(out[rows, :gains_cols], factor[rows])
    return out


def loo_std(model: FittedGp) -> float:
    """Root-mean-square leave-one-out error of ``model`` at its own rows, in the units of
    y: how far off the model is at a controller when that controller's window is left
    out. For seed 1's 0.2 N print on fcpd's plant it is 0.17 in ln cost, the plant's measured
    window-to-window noise."""
    y = model.gp.y_train_ * model.y_std + model.y_mean
    return float(np.sqrt(np.mean((y - loo_means(model)) ** 2)))


def predictive_score(prior: FittedGp, X_prior: np.ndarray, y_prior: np.ndarray,
                     X_own: np.ndarray, y_own: np.ndarray, window_std: float) -> float:
    """Log density of this print's costs ``y_own`` at ``X_own`` under the earlier prints'
    model conditioned on their rows ``X_prior`` (scaled to this reference), with the
    reference column levelled, so that the landscapes of the gains are compared.

    The model's own noise is fitted within prints and trusts a window too much for
    another print; each own window therefore gets ``window_std`` of noise, and the print
    as a whole a level offset of the same std shared by its windows (a print's drift, or
    its material lot, may sit a window's error above or below another's)."""
    level = np.array(X_prior, dtype=float)
    level[:, -1] = X_own[0, -1]
    # The posterior of prior's kernel on (level, y_prior), as fcpd.tuner.gp.condition and
    # scikit-learn's predict(return_cov=True) compute it, without the regressor object:
    # its fit would also evaluate the marginal likelihood, a second Cholesky per exponent.
    kernel = prior.gp.kernel_
    K = kernel(level)
    K[np.diag_indices_from(K)] += CONDITION_JITTER
    L = cholesky(K, lower=True, check_finite=False)
    alpha = cho_solve((L, True), (y_prior - prior.y_mean) / prior.y_std, check_finite=False)
    K_own = kernel(X_own, level)
    v = solve_triangular(L, K_own.T, lower=True, check_finite=False)
    cov_n = kernel(X_own) - v.T @ v  # with the model's own noise on the diagonal
    r = y_own - (K_own @ alpha * prior.y_std + prior.y_mean)
    n = len(y_own)
    cov = cov_n * prior.y_std**2 + window_std**2 * (np.eye(n) + np.ones((n, n)))
    _, logdet = np.linalg.slogdet(cov)
    return float(-0.5 * (r @ np.linalg.solve(cov, r) + logdet + n * np.log(2 * np.pi)))


def choose_exponent(X: np.ndarray, y: np.ndarray, n_prior: int, space: SearchSpace,
                    prior: FittedGp, reference_now: float) -> tuple[float, np.ndarray]:
    """The exponent for the next step and ``X`` scaled by it.

    ``X`` holds the rows as told, the earlier prints' ``n_prior`` first; ``prior`` is the
    earlier prints' own model, fitted on their rows as told. With no own row yet the
    answer is 0 (``X`` unchanged)."""
    if n_prior == 0 or n_prior == len(X):
        return 0.0, X
    window_std = loo_std(prior)
    score: dict[float, float] = {}
    rows: dict[float, np.ndarray] = {}
    for p in EXPONENT_GRID:
        rows[p] = scaled_rows(X, n_prior, space, p, reference_now)
        score[p] = predictive_score(prior, rows[p][:n_prior], y[:n_prior], X[n_prior:],
                                    y[n_prior:], window_std) \
            - 0.5 * (p / EXPONENT_PRIOR_STD) ** 2
    best = max(EXPONENT_GRID, key=lambda p: (score[p], -abs(p)))
    if score[best] - score[0.0] <= MIN_SCORE_GAIN:
        return 0.0, X
    return best, rows[best]
