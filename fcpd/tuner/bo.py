"""Continuous Bayesian optimisation of PID gains: an ask/tell tuner.

Use it with or without the daemon::

    from fcpd.config import TunerConfig
    from fcpd.tuner import Tuner

    tuner = Tuner(TunerConfig(), seed=1)
    for _ in range(60):
        gains = tuner.ask()              # the next controller to deploy
        rmse_n = run_window(gains)       # your 10 s window, or any cost to minimise
        tuner.tell(gains, rmse_n)
    print(tuner.best())                  # incumbent by posterior mean

The defaults encode what fcpd's own plants are like (docs/tuner.md, "An independent
plant"); for a plant known to be unlike them, ``TunerConfig.without_plant_assumptions()``.

By default the GP models ln(cost) (``cost_model = "log"``): window RMSEs span more than an
order of magnitude between good and unstable controllers; on a log scale the window noise is
roughly constant and one bad window does not flatten the model everywhere else. EI's ξ is in
the units of the modelled cost (with "log", 1e-3 ≈ a 0.1 % improvement).
"""

from __future__ import annotations

import asyncio
import math
import numbers
import os
from collections.abc import Iterable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import qmc

from fcpd.config import TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.acquisition import expected_improvement, maximise_ei, pareto_pick
from fcpd.tuner.gp import (
    FittedGp,
    condition_theta,
    fit_gp,
    on_one_blas_thread,
    with_noise_floor,
)
from fcpd.tuner.integral import NO_RULE, IntegralRule
from fcpd.tuner.negtransfer import MIN_WEIGHT, GuardKind, guarded_model
from fcpd.tuner.scaling import choose_exponent, scaled_rows
from fcpd.tuner.space import SearchSpace
from fcpd.tuner.store import short_repr
from fcpd.tuner.tracemodel import (
    TraceSuggestion,
    WindowTrace,
    chosen_windows,
    clamped_share,
    normal_equations,
    trace_judge,
    trace_suggest,
    window_rmse,
    window_weights,
)

# The trace model keeps the newest this many windows' traces (fcpd.tuner.tracemodel;
# 240 kB each at 1 kHz): a 60-window print keeps them all.
TRACES_KEPT = 120
# Zero-shot: how far (in the unit cube) the first controller may move from the best
# controller an earlier print ran.
ZERO_SHOT_STEP = 0.15


def deployable_argmin(values: np.ndarray, X_unit: np.ndarray, rule: IntegralRule) -> int:
    """Index of the lowest value among controllers that can run on their own (they obey
    ``rule``, fcpd.tuner.integral), or among all when none can.

    In a running print a controller with Ki ≈ 0 inherits the integral term its
    predecessors built and may score well for one window; deployed as *the* controller it
    cannot find the feed level and leaves an offset (docs/controller.md). The incumbent is
    what a user deploys, so it must carry integral action. A value of +inf (an aborted
    window, :func:`without_aborted`) is never chosen while a finite one exists: an aborted
    controller loses even to one that breaks the rule.
    """
    values = np.asarray(values, dtype=float)
    finite = np.isfinite(values)
    ok = rule.ok(X_unit) & finite
    if not ok.any():
        if finite.any():
            ok = finite
        else:
            return int(np.argmin(values))
    idx = np.flatnonzero(ok)
    return int(idx[np.argmin(values[idx])])


@dataclass(frozen=True)
class Incumbent:
    """The best controller so far, chosen by the GP's posterior mean at tried points."""

    gains: Gains
    index: int  # which told observation (0-based)
    observed_cost: float
    predicted_cost: float


@dataclass(frozen=True)
class Suggestion:
    """What one GP step produced (a plain value, so it can cross a process boundary)."""

    x: np.ndarray
    expected_improvement: float
    incumbent_index: int
    incumbent_mean: float
    theta: np.ndarray
    pid: int  # the process that computed it (the worker's, when off the event loop)
    prior_weight: float = 1.0  # the negative-transfer guard's weight of earlier prints
    prior_theta: np.ndarray | None = None  # hyperparameters of the prior-only GP
    # The model's expected cost of the incumbent in the next window (with the drift model,
    # incumbent_mean is the gains component alone, which compares but is not a level).
    incumbent_now: float | None = None
    # Hyperparameters of the judge's own model (judge_drift_interaction false), if fitted.
    judge_theta: np.ndarray | None = None
    # The gain-scaling exponent the earlier prints' rows were carried over with
    # (fcpd.tuner.scaling; 0 without transfer or without scaling).
    scale_exponent: float = 0.0


@on_one_blas_thread
def suggest(
    X: np.ndarray,
    y: np.ndarray,
    xi: float,
    n_candidates: int,
    n_restarts: int,
    seed: int,
    warm_theta: np.ndarray | None,
    context: np.ndarray | None = None,
    n_own: int | None = None,
    guard: GuardKind = "rank",
    prior_theta: np.ndarray | None = None,
    rule: IntegralRule = NO_RULE,
    time_aware: bool = False,
    explore_probability: float = 0.0,
    length_scale_prior: bool = False,
    drift_interaction: bool = False,
    explore_on_repeat: bool = False,
    previous_incumbent: int | None = None,
    incumbent_margin: float = 0.0,
    log_cost: bool = True,
    judge_noise_floor: float = 0.0,
    judge_drift_interaction: bool = True,
    judge_warm_theta: np.ndarray | None = None,
    trust_radius: float = 0.0,
    scaling_space: SearchSpace | None = None,
    scale_exponent: float = 0.0,
    gain_margin: GainMargin | None = None,
    aborted: Sequence[int] = (),
) -> Suggestion:
    """Fit the GP to (X, y) and return the EI-maximising point. Pure and deterministic.

    Transfer mode: the last ``n_own`` rows of X are this print's, the others come from
    earlier prints, and ``context`` (the current reference, scaled) is the trailing input
    column, held fixed while the gains are searched. With no own row yet the answer is the
    gains with the best posterior mean at this reference (zero-shot). Once there are own
    rows, ``guard`` weighs the earlier prints' rows by how well they explain them
    (fcpd.tuner.negtransfer); the prior-only GP it needs is fitted once (when
    ``prior_theta`` is None) and its hyperparameters are returned for the next calls.
    Proposals and the incumbent obey ``rule`` (enough integral action for a window to
    judge them: fcpd.tuner.integral). ``time_aware``: the last column of X is the window's time in
    the print and the last entry of ``context`` the next window's (fcpd.tuner.gp).
    ``explore_probability``: the share of steps that take an ε-PF point instead of EI's;
    ``length_scale_prior``: the MAP fit on the gains' length scales (the tuner asks for it
    on a cold start only);
    ``drift_interaction``: with ``time_aware``, the gains component depends on time too and
    tried controllers are compared by their mean over the print (:func:`mean_at`);
    ``explore_on_repeat`` (with ``explore_probability`` > 0): a step whose EI point repeats
    a controller already run twice explores instead (:func:`repeats`);
    ``previous_incumbent`` (an index into this print's rows) stays the incumbent unless
    another tried controller is judged ``incumbent_margin`` cheaper (:func:`keep_incumbent`;
    ``log_cost``: y is ln cost; ``judge_noise_floor``: :func:`judge_incumbent`). EI's
    reference is the lowest judged mean either way. ``judge_drift_interaction`` False (with
    ``drift_interaction``): the incumbent is judged by a second fit without the gains ×
    time interaction (:func:`judge_model`; ``judge_warm_theta`` warm-starts it), while EI
    still searches on the interaction model, so the proposals do not change.
    ``trust_radius`` > 0 (transfer mode): EI searches only within that distance of a
    controller some print ran (a row of X; :func:`fcpd.tuner.acquisition.within`).
    ``scaling_space`` (transfer mode): the earlier prints' gains are carried to this
    reference by a common scaling whose exponent the data choose
    (:mod:`fcpd.tuner.scaling`), starting from ``scale_exponent``, the previous step's; X
    holds the rows as told and the chosen exponent is returned.
    ``gain_margin``: the incumbent is judged by its expected cost over a spread of the
    plant's gain (:func:`margin_mean`); EI's reference stays the plain judged mean.
    """
    rng = np.random.default_rng(seed)
    n_ctx = 0 if context is None else len(context)
    gains_cols = X.shape[1] - n_ctx
    n_prior = len(X) - n_own if n_own is not None else 0
    exponent = 0.0
    X_told = X
    # The gain scaling applies when there are earlier rows to carry to this reference.
    space = scaling_space if context is not None and n_prior > 0 else None
    reference_now = float(context[-1]) if context is not None else math.nan
    if space is not None:
        X = scaled_rows(X_told, n_prior, space, scale_exponent, reference_now)
    model = fit_gp(X, y, seed, n_restarts, warm_theta, time_aware,
                   gains_cols if length_scale_prior else 0, drift_interaction)
    if space is not None and n_own:
        # (Before the first own window the exponent stays 0: nothing to judge it by.)
        # The exponent is judged by the earlier prints' own model (fitted once, on their
        # rows as told), whose fit the conflict between references has not shaped.
        prior_like, prior_theta = prior_model(X_told[:n_prior], y[:n_prior], seed,
                                              n_restarts, prior_theta)
        exponent, X_scaled = choose_exponent(X_told, y, n_prior, space, prior_like,
                                             reference_now)
        if exponent != scale_exponent:
            X = X_scaled
            model = fit_gp(X, y, seed, 0, model.theta, time_aware,
                           gains_cols if length_scale_prior else 0, drift_interaction)
    theta = model.theta
    weight = 1.0
    if n_own and n_own < len(X) and guard != "none":
        prior, prior_theta = prior_model(X[: len(X) - n_own], y[: len(y) - n_own], seed,
                                         n_restarts, prior_theta)
        model, weight = guarded_model(model, prior, X, y, n_own, guard, seed)
    own = slice(len(X) - (len(X) if n_own is None else n_own), len(X))
    if own.start == own.stop:
        # Zero-shot: among controllers some earlier print actually ran, the one the model
        # expects to be best at this reference. Restricting to tried gains keeps a thin or
        # flat prior from sending the first window to an arbitrary corner of the box.
        assert context is not None
        # (Scaled earlier controllers may lie outside the box: they run on its face.)
        tried = np.unique(np.clip(X[:, : X.shape[1] - n_ctx], 0.0, 1.0), axis=0)
        # The first controller must find the feed level on its own: one with Ki ≈ 0 scored
        # well in earlier prints only on the integral its predecessors built (measured:
        # 0.08 N zero-shot with Ki = 1.1 against 0.03 N for its neighbours with Ki = 50).
        with_integral = tried[rule.ok(tried)]
        if len(with_integral):
            tried = with_integral
        mean, _ = model.predict(np.hstack([tried, np.broadcast_to(context,
                                                                   (len(tried), n_ctx))]))
        i = int(np.argmin(mean))
        # Then let the model interpolate, but only within a short step of that controller.
        x, best_mean = tried[i], float(mean[i])
        step = ZERO_SHOT_STEP
        res = minimize(
            lambda z: float(model.predict(np.append(z, context).reshape(1, -1))[0][0]),
            x, method="L-BFGS-B", options={"maxiter": 50},
            bounds=[(max(0.0, v - step), min(1.0, v + step)) for v in x],
        )
        z = rule.lift(np.asarray(res.x))
        z_mean = float(model.predict(np.append(z, context).reshape(1, -1))[0][0])
        if z_mean < best_mean:
            x, best_mean = z, z_mean
        # With no own row the model *is* the prior-only GP: keep its hyperparameters for
        # the guard, so no later call pays for a second fit.
        return Suggestion(x=x, expected_improvement=0.0, incumbent_index=-1,
                          incumbent_mean=best_mean, theta=theta, pid=os.getpid(),
                          prior_theta=theta)
    judge = model
    if separate_judge(time_aware, drift_interaction, judge_drift_interaction):
        judge = judge_model(X, y, seed, n_restarts, judge_warm_theta,
                            gains_cols if length_scale_prior else 0)
    inc, mean_obs, now = judge_incumbent(judge, X[own], gains_cols, context, rule, time_aware,
                                         previous_incumbent, incumbent_margin, log_cost,
                                         judge_noise_floor, gain_margin, aborted)
    if judge is not model:
        mean_obs = mean_at(model, X[own])  # EI's reference and anchors: the search model
    # EI improves on the best judged controller, whichever one the margin keeps reported.
    best = float(mean_obs[deployable_argmin(mean_obs, X[own], rule)])
    anchors = X[own][np.argsort(mean_obs)[:3], :gains_cols]
    explore = explore_probability > 0 and rng.random() < explore_probability
    trust = ((X[:, :gains_cols], trust_radius) if trust_radius > 0 and n_own is not None
             else None)
    x, ei = maximise_ei(model, best, xi, rng, n_candidates, anchors, context=context,
                        rule=rule, trust=trust)
    if explore_probability > 0 and explore_on_repeat and not explore:
        explore = repeats(x, X[own, :gains_cols])
    if explore:
        x = pareto_pick(model, rng, n_candidates, gains_cols, context, rule)
        ei = float(expected_improvement(*model.predict(
            np.append(x, context if context is not None else []).reshape(1, -1)),
            best, xi)[0])
    return Suggestion(x=x, expected_improvement=ei, incumbent_index=inc,
                      incumbent_mean=best, theta=theta, pid=os.getpid(),
                      prior_weight=weight, prior_theta=prior_theta, incumbent_now=now,
                      judge_theta=judge.theta if judge is not model else None,
                      scale_exponent=exponent)


# A proposal this close (Euclidean, unit cube of the gains) to a tried controller repeats
# it: 0.02 is 1 of Kp or Ki and 2 of Kd or Kdd in the default box, well inside the length
# scales the fit finds (0.3-1).
REPEAT_RADIUS = 0.02
# ... and it is a repeat worth a window of exploration once that many windows ran there.
REPEAT_COUNT = 2


def repeats(x: np.ndarray, tried: np.ndarray) -> bool:
    """Whether ``x`` repeats a controller of ``tried`` (this print's gains rows) that ran
    at least ``REPEAT_COUNT`` times. Under window noise EI's best move can be to re-measure
    the incumbent: it was measured doing so for 30 windows in a row (docs/tuner.md), which
    teaches the model nothing about the rest of the box."""
    near = np.linalg.norm(tried - x, axis=1) <= REPEAT_RADIUS
    return int(np.count_nonzero(near)) >= REPEAT_COUNT


# With the gains × time interaction a controller is judged by its mean over this many
# times spread over the print so far.
JUDGE_TIMES = 8


def mean_at(model: FittedGp, rows: np.ndarray) -> np.ndarray:
    """The posterior mean by which tried controllers compare (the gains component at
    ``rows``). With the gains × time interaction the landscape changes over the print, and
    a controller is judged by its mean over the print's time so far, not at one moment: a
    user deploys it for prints whose drift is not this window's."""
    if not model.interaction:
        return model.predict_mean(rows)
    t_max = float(np.max(model.gp.X_train_[:, -1]))
    total = np.zeros(len(rows))
    grid = np.linspace(0.0, t_max, JUDGE_TIMES)
    for t in grid:
        r = rows.copy()
        r[:, -1] = t
        total += model.predict_mean(r)
    out: np.ndarray = total / len(grid)
    return out


def keep_incumbent(mean_obs: np.ndarray, X_own: np.ndarray, rule: IntegralRule, best: int,
                   previous: int | None, margin: float, log_cost: bool) -> int:
    """``previous`` when it is still deployable and ``best`` is not judged at least the
    fraction ``margin`` cheaper than it, else ``best``.

    Near the optimum many tried controllers are within a few percent of each other, and a
    window's noise and the drift reorder them from one step to the next; without a margin
    the incumbent changed hands among them and, now and then, to one a few percent worse
    on average than the one it replaced (docs/tuner.md, "Incumbent margin").
    """
    if previous is None or not 0 <= previous < len(mean_obs) or previous == best:
        return best
    if not math.isfinite(float(mean_obs[previous])):
        return best  # an aborted controller (without_aborted) keeps no place
    if rule.ok(X_own[previous : previous + 1])[0] != rule.ok(X_own[best : best + 1])[0]:
        return best  # a deployable controller always wins over one that is not
    kept = float(mean_obs[previous])
    needed = -math.log1p(-margin) if log_cost else margin * abs(kept)
    return previous if float(mean_obs[best]) > kept - needed else best


def separate_judge(time_aware: bool, drift_interaction: bool,
                   judge_drift_interaction: bool) -> bool:
    """Whether the incumbent is judged by its own model (:func:`judge_model`): only the
    drift model's interaction can be left out of the judgement."""
    return time_aware and drift_interaction and not judge_drift_interaction


def judge_model(X: np.ndarray, y: np.ndarray, seed: int, n_restarts: int,
                warm_theta: np.ndarray | None, prior_inputs: int) -> FittedGp:
    """The drift model without the gains × time interaction, fitted to the same rows
    (time-aware X): the judge's model when ``judge_drift_interaction`` is false. The
    interaction lets a controller's cost depend on the moment of the print it ran at,
    which the search needs; judged with it, controllers that ran together at a moment
    that made every window cheap can take the credit for the moment (docs/tuner.md,
    "Judge model", where it is measured and left off by default)."""
    return fit_gp(X, y, seed, n_restarts, warm_theta, True, prior_inputs, False)


# The three-point Gauss–Hermite rule for a normal spread of the plant's gain: the gains
# scaled by 1 - m, 1 and 1 + m with these weights (the spread's std is m / √3).
MARGIN_WEIGHTS = (1 / 6, 2 / 3, 1 / 6)


@dataclass(frozen=True)
class GainMargin:
    """``judge_gain_margin``: the fraction the plant's gain may be off by, and the search
    space whose gains are scaled (unit rows to gains and back)."""

    space: SearchSpace
    fraction: float


def margin_mean(model: FittedGp, X_own: np.ndarray, gains_cols: int, margin: GainMargin,
                at_one: np.ndarray, log_cost: bool) -> np.ndarray:
    """Each row's expected cost (modelled units) when the plant's gain is off by a normal
    factor: the judged means (:func:`mean_at`) of its gains × (1 − m), 1 and 1 + m, averaged
    with :data:`MARGIN_WEIGHTS` in *cost*, not ln cost, so that a stability edge just above
    a controller weighs in full. ``at_one``: the judged means of the rows as they are.

    A drift or a change of plant that raises the loop's gain acts on it as a common
    scaling of all four gains does, and a controller that is cheapest only beside the
    edge is fragile in every print whose drift differs (docs/tuner.md, "Screens of
    2026-12-18"). Scaled copies are clipped to the box; a copy past it is judged at the
    box's face.
    """
    f = margin.fraction
    total = np.zeros(len(X_own))
    for factor, w in zip((1 - f, 1.0, 1 + f), MARGIN_WEIGHTS, strict=True):
        if factor == 1.0:
            m = at_one
        else:
            rows = X_own.copy()
            rows[:, :gains_cols] = np.clip(margin.space.scale_unit(
                X_own[:, :gains_cols], np.full(len(X_own), factor)), 0.0, 1.0)
            m = mean_at(model, rows)
        total += w * (np.exp(m) if log_cost else m)
    out: np.ndarray = np.log(total) if log_cost else total
    return out


def judge_incumbent(model: FittedGp, X_own: np.ndarray, gains_cols: int,
                    context: np.ndarray | None, rule: IntegralRule,
                    time_aware: bool, previous: int | None = None, margin: float = 0.0,
                    log_cost: bool = True,
                    noise_floor: float = 0.0,
                    gain_margin: GainMargin | None = None,
                    aborted: Sequence[int] = ()) -> tuple[int, np.ndarray, float]:
    """The incumbent among this print's rows ``X_own``: its index, every row's judged mean
    (:func:`mean_at`), and the model's cost of the incumbent run with ``context`` (the next
    window's fixed inputs; with the drift model a level, :func:`level_at`). ``previous``
    and ``margin``: :func:`keep_incumbent`. ``noise_floor`` > 0 (modelled units): the
    controllers are ranked by a copy of the model whose observation noise is at least
    that (:func:`fcpd.tuner.gp.with_noise_floor`), which smooths the ranking over
    neighbouring controllers. ``gain_margin``: the controllers are ranked by their expected
    cost over a spread of the plant's gain (:func:`margin_mean`). ``aborted``: rows of
    windows the guard ended early, never the incumbent while another row is there (the
    model may rank a controller that tripped the guard well by its neighbours)."""
    mean_obs = mean_at(model, X_own)
    # The smoothed model ranks the controllers only: EI's reference and the incumbent's
    # expected cost stay the fitted model's, so the floor changes no proposal.
    ranker = with_noise_floor(model, noise_floor) if noise_floor > 0 else model
    score = mean_at(ranker, X_own) if ranker is not model else mean_obs
    if gain_margin is not None and gain_margin.fraction > 0:
        score = margin_mean(ranker, X_own, gains_cols, gain_margin, score, log_cost)
    score = without_aborted(score, aborted)
    inc = keep_incumbent(score, X_own, rule, deployable_argmin(score, X_own, rule),
                         previous, margin, log_cost)
    now = (level_at(model, X_own[inc, :gains_cols], context) if time_aware
           else float(mean_obs[inc]))
    return inc, mean_obs, now


def without_aborted(score: np.ndarray, aborted: Sequence[int]) -> np.ndarray:
    """``score`` with the aborted rows made unelectable (+inf), unless every row aborted."""
    if not aborted or len(aborted) >= len(score):
        return score
    out = np.array(score, dtype=float, copy=True)
    out[list(aborted)] = np.inf
    return out


def level_at(model: FittedGp, gains_unit: np.ndarray, context: np.ndarray | None) -> float:
    """The model's expected cost (modelled units) of ``gains_unit`` run with ``context`` (the
    next window's time, with the drift model): a level, where ``predict`` compares."""
    row = np.append(gains_unit, context if context is not None else []).reshape(1, -1)
    return float(model.predict_level(row)[0])


def restarts_for(cfg: TunerConfig, n_rows: int, warm: bool = True) -> int:
    """Random restarts of the hyperparameter fit on ``n_rows`` rows (this print's windows and
    any earlier prints' trials): only while there are at most ``cfg.restarts_until_n`` of
    them, or when there is no previous fit to start from (``warm`` False). With more rows
    the previous fit is a good start and the restarts were most of a step's time."""
    return cfg.n_restarts if n_rows <= cfg.restarts_until_n or not warm else 0


def prior_model(X: np.ndarray, y: np.ndarray, seed: int, n_restarts: int,
                theta: np.ndarray | None) -> tuple[FittedGp, np.ndarray]:
    """The GP of earlier prints alone: fitted on the first call, conditioned after."""
    if theta is None:
        fitted = fit_gp(X, y, seed, n_restarts, None, prior_inputs=0)
        return fitted, fitted.theta
    return condition_theta(X, y, theta), theta


# The reference force enters the GP scaled by the largest reference the config allows
# (control.reference_n <= 5 N), so every allowed F_r keeps its own place on [0, 1].
REFERENCE_SCALE_N = 5.0
# Time enters the GP as the window index over this many windows (a 10-minute print).
TIME_SCALE_WINDOWS = 60.0


def _reference_unit(reference_n: float, scale_n: float = REFERENCE_SCALE_N) -> float:
    """F_r as the GP's fifth input: over ``scale_n``, REFERENCE_SCALE_N or the largest
    reference a tuner meets above it (a plant whose forces are larger than fcpd's)."""
    return reference_n / scale_n


def _is_number(v: object) -> bool:
    """A real number a gain, a force or a cost can be: not a bool (True is not 1 N), not
    text (``"0.2"`` failed deep in numpy, or as a bare TypeError)."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_)


@dataclass(frozen=True)
class PriorTrial:
    """A trial from an earlier print, for transfer learning."""

    gains: Gains
    reference_n: float
    cost_norm: float  # RMSE / F_r


class Tuner:
    """Proposes gains (``ask``) and learns from each window's cost (``tell``).

    Without a prior: the first controller is ``cfg.first_gains()``: ``manual_gains``
    (with ``"manual"``: the paper's hand tuning if none are given); with ``"relay"``, or
    ``"auto"`` and no manual gains, the relay's gentle ``relay.warmup_gains`` until
    :meth:`seed_first` puts a relay's controller there (a Tuner runs no relay window
    itself); with ``"random"`` a random point. Then ``cfg.n_initial`` Latin-hypercube
    points; then GP + EI.

    With a ``prior`` (transfer learning, as in the paper): F_r becomes a fifth input and the
    modelled cost is RMSE/F_r, so trials at other references inform this one. The first
    controller is the one with the best posterior mean at ``reference_n`` (zero-shot); after
    that, GP + EI with F_r held at ``reference_n``. At most ``cfg.transfer_max_prior`` prior
    trials are used, the nearest in F_r first, so each proposal stays within its time budget.
    """

    def __init__(
        self,
        cfg: TunerConfig,
        seed: int,
        space: SearchSpace | None = None,
        *,
        reference_n: float | None = None,
        prior: Iterable[PriorTrial] = (),
    ) -> None:
        prior = tuple(prior)  # any iterable: a generator failed on len()
        self.cfg = cfg
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        self.seed = seed
        self.space = space or SearchSpace(cfg.bounds, cfg.derivative_log_knee)
        self._space_given = space is not None
        self._rng = np.random.default_rng(seed)
        if reference_n is not None and not (_is_number(reference_n)
                                            and math.isfinite(reference_n) and reference_n > 0):
            raise ValueError(f"reference_n must be a finite force > 0 (N), got"
                             f" {reference_n!r}")
        for i, p in enumerate(prior):
            self._check_prior(i, p)
        # An earlier print's trial outside this box (a printer whose bounds were wider)
        # is left out: on the box's face it would tell the GP a cost of gains it never ran.
        inside = [p for p in prior if not self.space.outside(p.gains)]
        self.prior_outside_box = len(prior) - len(inside)
        prior = inside
        self.transfer = bool(prior)
        if self.transfer and reference_n is None:
            raise ValueError("transfer learning needs the current reference_n")
        self.reference_n = reference_n
        # Every reference keeps its own place in [0, 1] (the gain scaling works on their
        # ratios): REFERENCE_SCALE_N, or the largest one here when that is above it.
        self._reference_scale_n = max([REFERENCE_SCALE_N, reference_n or 0.0,
                                       *(p.reference_n for p in prior)])
        self._context = (np.array([_reference_unit(reference_n, self._reference_scale_n)])
                         if self.transfer and reference_n is not None else None)
        # Time as a GP input (cold start only: earlier prints drifted on their own).
        self.time_aware = cfg.model_drift and not self.transfer
        # The length-scale prior is for a cold start's thin data (fcpd.tuner.gp); with
        # transfer the earlier prints' rows inform the length scales, and the prior was
        # measured to move the synthetic zero-shot from 1.08 to 1.13 x the optimum.
        self.length_scale_prior = cfg.length_scale_prior and not self.transfer
        # Nearest in F_r first; among equals, the newest (prior is oldest first). The
        # distance is rounded to 1 nN: unrounded, |0.2 - 0.3| < |0.4 - 0.3| by float error,
        # and a print between two references kept only the lower one's trials.
        order = sorted(range(len(prior)),
                       key=lambda i: (round(abs(prior[i].reference_n - (reference_n or 0.0)), 9),
                                      -i))
        chosen = [prior[i] for i in order[: cfg.transfer_max_prior]]
        self.prior_used = len(chosen)
        self.prior_references_n = sorted({p.reference_n for p in chosen})
        self._prior_X = [np.append(self.space.to_unit(p.gains),
                                   _reference_unit(p.reference_n, self._reference_scale_n))
                         for p in chosen]
        self._prior_y = [self._model_cost(p.cost_norm) for p in chosen]
        # The cold start's design. With a prior it is kept for the case the guard rejects
        # the prior: the print then goes on exactly as a cold start would have begun.
        # The rule works on the box actually searched (``space`` may differ from
        # cfg.bounds), and one that leaves no Ki for any Kp is a configuration error.
        lo, hi = self.space.low, self.space.high
        self.rule = IntegralRule(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]),
                                 cfg.min_ki_fraction, cfg.integral_time_max_s)
        unmet = self.rule.unmet()
        if unmet:
            raise ValueError(unmet)
        design = self.rule.lift(
            qmc.LatinHypercube(d=self.space.dim, seed=self._rng).random(cfg.n_initial))
        first = (
            self.space.to_unit(Gains(**cfg.first_gains().model_dump()))
            # A relay seeds it later (seed_first).
            if cfg.initial in ("manual", "auto", "relay")
            else self.rule.lift(self._rng.random(self.space.dim))
        )
        cold_design = [first, *design]
        self._design: list[np.ndarray] = [] if self.transfer else cold_design
        self._fallback: list[np.ndarray] = cold_design if self.transfer else []
        self._X: list[np.ndarray] = []
        self._y: list[float] = []
        self._costs: list[float] = []
        self._complete_costs: list[float] = []  # without aborted windows
        # Aborted windows told before any complete one: their cost is provisional and
        # follows the cap (abort_cost_factor x the worst complete window) once there is one.
        self._provisional: list[int] = []
        self._aborted: list[int] = []  # in the order told, so ascending
        self._gains: list[Gains] = []
        self._theta: np.ndarray | None = None
        self._judge_theta: np.ndarray | None = None  # the judge's own model, if any
        self._incumbent: int | None = None
        self._incumbent_at_n = -1  # number of observations the incumbent was computed on
        self._incumbent_now = math.nan  # the model's cost of the incumbent, next window
        self.last_ei: float | None = None
        self.last_suggest_pid: int | None = None
        self.last_prior_weight = 1.0
        self._prior_theta: np.ndarray | None = None
        # Set when the guard rejects the prior: from then on this print is tuned cold,
        # starting with the cold start's space-filling design at this observation count.
        self.prior_dropped_at: int | None = None
        # The exponent of the gain scaling that carries earlier prints' controllers to this
        # reference (fcpd.tuner.scaling), as the last GP step chose it.
        self._scale_exponent = 0.0
        # Windows told with their trace, by observation index, and the normal equations
        # of those a trace-model step has already reduced (fcpd.tuner.tracemodel).
        self._traces: dict[int, WindowTrace] = {}
        self._equations: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # Every window told with a trace, kept or summed away: its controller counts in
        # each window's weight (tracemodel.window_weights).
        self._traced: list[int] = []
        self._trace_rmse: dict[int, float] = {}  # each kept trace's own RMSE
        self._trace_clamped: dict[int, float] = {}  # and its clamped share
        self._trace_rmse_n = math.nan  # the trace model's RMSE of its incumbent (N)
        self._incumbent_by_trace = False  # whether the trace model chose _incumbent

    def _check_prior(self, i: int, p: PriorTrial) -> None:
        """Refuse an earlier print's trial the GP cannot use, naming it (0-based)."""
        what = None
        if not isinstance(p.gains, Gains):
            what = f"gains must be Gains(kp, ki, kd, kdd) (got {p.gains!r})"
        elif not all(_is_number(v) for v in (*p.gains.as_tuple(), p.reference_n,
                                             p.cost_norm)):
            what = (f"gains, reference_n and cost_norm must be numbers (got {p.gains!r},"
                    f" {p.reference_n!r}, {p.cost_norm!r})")
        elif not all(math.isfinite(g) for g in p.gains.as_tuple()):
            what = f"gains must be finite (got {p.gains})"
        elif not (math.isfinite(p.reference_n) and p.reference_n > 0):
            what = f"reference_n must be a finite force > 0 (got {p.reference_n!r})"
        elif not math.isfinite(p.cost_norm) or p.cost_norm < 0 or (
                p.cost_norm == 0 and self._log_cost):
            what = (f"cost_norm must be a finite number > 0 (got {p.cost_norm!r}; RMSE / F_r"
                    " of a complete window)")
        if what is not None:
            raise ValueError(f"prior trial {i}: {what}")

    # -- data ---------------------------------------------------------------------------
    @property
    def n_observations(self) -> int:
        return len(self._y)

    @property
    def scale_exponent(self) -> float:
        """The exponent p by which the last GP step carried earlier prints' gains to this
        reference (gains × (F_r / F_earlier)^p; 0: as they ran, and always without
        transfer or with ``transfer_gain_scaling`` off)."""
        return self._scale_exponent

    def _gain_margin(self) -> GainMargin | None:
        """``cfg.judge_gain_margin`` for the judge, or None when it is off."""
        m = self.cfg.judge_gain_margin
        return GainMargin(self.space, m) if m > 0 else None

    def _scaling_space(self) -> SearchSpace | None:
        """The space the gain scaling maps with, when it is on for this print."""
        on = self.transfer and self.cfg.transfer_gain_scaling and bool(self._prior_X)
        return self.space if on else None

    @property
    def incumbent_current(self) -> bool:
        """Whether the last GP step judged the incumbent on every window told so far, so
        ``best(refit=False)`` needs no fit to be up to date."""
        return self._incumbent_at_n == self.n_observations

    @property
    def trace_model_on(self) -> bool:
        """Whether the next step proposes and judges by the window traces' model
        (``cfg.trace_model``: a cold start with at least ``trace_model_after`` traces)."""
        return (self.cfg.trace_model and not self.transfer
                and len(self._traces) >= self.cfg.trace_model_after
                and len(self._complete_costs) > 0)

    def tell(self, gains: Gains, cost: float, trace: WindowTrace | None = None) -> None:
        """Report the cost of a window run with ``gains``; ``trace``, if given, is the
        window's force, feed and head speed tick by tick (fcpd.tuner.tracemodel).

        ``math.inf`` means the window diverged (a harness whose simulation blew up, an
        RMSE that overflowed): it is told as :meth:`tell_aborted` tells an aborted window,
        with the capped cost, so one unstable controller does not stop a tuning run. A NaN
        or negative cost says nothing about the controller and is refused, with nothing
        told; so are gains outside the search box (``cfg.bounds``), which the GP could
        only file at the box's face.
        """
        # Any real number (numpy, a 0-d array, Fraction, Decimal), but not a bool (True was
        # told as a cost of 1) or text; observed_cost comes back as a float.
        if (isinstance(cost, bool | np.bool_ | str | bytes | complex | np.complexfloating)
                or np.ndim(cost) != 0):
            # (A complex's imaginary part, or an array's shape, would be dropped unseen.)
            raise ValueError(f"cost must be a number, got {cost!r}; nothing was told")
        try:
            told, cost = cost, float(cost)
        except OverflowError:
            raise ValueError(f"cost {short_repr(cost)} is too large for a float; nothing"
                             " was told") from None
        except (TypeError, ValueError):
            raise ValueError(f"cost must be a number, got {short_repr(cost)}; nothing"
                             " was told") from None
        if math.isinf(cost) and told not in (math.inf, -math.inf):
            # Decimal("1e400") became inf: it would have been told as a diverged window.
            raise ValueError(f"cost {short_repr(told)} is too large for a float; nothing was"
                             " told")
        if trace is not None and not isinstance(trace, WindowTrace):
            raise TypeError(f"trace must be a fcpd.tuner.tracemodel.WindowTrace or None, got"
                            f" {type(trace).__name__}; nothing was told")
        if cost == math.inf:
            self.tell_aborted(gains)
            return
        self._check_inside(gains)
        if not math.isfinite(cost) or cost < 0:
            least = "> 0" if self._log_cost else ">= 0"
            raise ValueError(f"cost must be a number {least} (math.inf for a window that"
                             f" diverged), got {cost!r}; nothing was told")
        # What the model takes (per F_r with transfer, as _observed divides), checked
        # before anything is told: it may overflow or underflow where the cost does not.
        per_fr = cost
        if self._context is not None:
            assert self.reference_n is not None
            per_fr = cost / self.reference_n
        if not math.isfinite(per_fr):
            raise ValueError(f"cost {cost!r} divided by F_r is not a finite number; nothing"
                             " was told (math.inf says the window diverged)")
        if self._log_cost and per_fr == 0:
            # (A subnormal cost divided by F_r is 0 too: ln failed after it was counted.)
            why = ("the cost must be > 0" if cost == 0 else
                   f"the cost divided by F_r ({self.reference_n!r} N) underflows to 0")
            raise ValueError(f"cost {cost!r}: with cost_model = \"log\" {why} (a window's"
                             " RMSE is never exactly 0; ln 0 would outweigh every other"
                             " window); nothing was told")
        self._complete_costs.append(cost)
        self._tell(gains, cost)
        if trace is not None and self.cfg.trace_model and not self.transfer:
            # (Not kept where no trace-model step will use it: they piled up unreduced.)
            i = self.n_observations - 1
            self._traces[i] = trace
            self._traced.append(i)
            self._trace_rmse[i] = window_rmse(trace)
            self._trace_clamped[i] = clamped_share(trace)
            self._forget_old_traces()
        if self._provisional:
            capped = self.cfg.abort_cost_factor * max(self._complete_costs)
            for i in self._provisional:
                self._set_cost(i, capped)

    def _check_inside(self, gains: Gains) -> None:
        """Refuse gains the GP cannot place: outside the search box (``cfg.bounds``) or not
        finite. Clipped onto the box's face, their cost would be filed under gains that
        never ran."""
        if not isinstance(gains, Gains):
            # A tuple or an array failed deep inside with "no attribute 'as_tuple'".
            raise TypeError(f"gains must be fcpd.loop.gains.Gains(kp, ki, kd, kdd), got"
                            f" {type(gains).__name__} {gains!r}: build one with"
                            " Gains(*values); nothing was told")
        if not all(_is_number(v) for v in gains.as_tuple()):
            raise TypeError(f"gains must be numbers, got {gains!r}; nothing was told")
        bad = self.space.outside(gains)
        if bad:
            # The box is the ``space`` given to the Tuner when there is one, not the
            # config's (whose advice sent a harness to widen a box that was not the one).
            widen = "the Tuner's space= box" if self._space_given else "[tuner.bounds]"
            raise ValueError(f"gains outside the search box: {'; '.join(bad)} (widen"
                             f" {widen} to tune there); nothing was told")

    def _tell(self, gains: Gains, cost: float) -> None:
        x = self.space.to_unit(gains)
        if self._context is not None:
            x = np.append(x, self._context)
        self._y.append(self._observed(cost))
        if self.time_aware:
            # Stamped after its cost is counted: window k at (k + 1) / 60, so the next
            # proposal (asked at n / 60) is at the last window's drift. A stamp of k / 60
            # raised the regret at 60 windows (docs/tuner.md, "The drift also moves").
            x = np.append(x, self._time_unit(self.n_observations))
        self._X.append(x)
        self._costs.append(cost)
        self._gains.append(gains)

    def _observed(self, cost: float) -> float:
        """A window's cost as the GP models it (per F_r with transfer; ln with "log")."""
        if self._context is not None:
            assert self.reference_n is not None
            return self._model_cost(cost / self.reference_n)
        return self._model_cost(cost)

    def _set_cost(self, i: int, cost: float) -> None:
        """Revise observation ``i``'s cost (a provisional abort's, once capped)."""
        self._costs[i] = cost
        self._y[i] = self._observed(cost)

    def tell_aborted(self, gains: Gains, rmse_so_far_n: float | None = None) -> float:
        """Report a window the safety guard ended early (over-force, oscillation).

        Its own RMSE covers only part of a window and may be huge, so it is scored with a
        capped cost: ``abort_cost_factor`` × the worst *complete* window so far — clearly
        bad to the GP, never so large that it flattens the model elsewhere. Before any
        complete window, the RMSE it measured (or 1 N when there is none). Returns the
        cost told. Gains outside the search box raise ``ValueError``, as in :meth:`tell`,
        an ``rmse_so_far_n`` that is not a number ``TypeError``, and a NaN or negative one
        ``ValueError``; either way nothing is told.
        """
        self._check_inside(gains)
        if rmse_so_far_n is not None and not _is_number(rmse_so_far_n):
            # Checked before anything changes: a failure after the provisional mark had
            # left it on the next window told, which was then capped as if aborted.
            raise TypeError(f"rmse_so_far_n must be a number (N) or None, got"
                            f" {rmse_so_far_n!r}; nothing was told")
        if rmse_so_far_n is not None:
            try:
                value = float(rmse_so_far_n)
            except OverflowError:  # 10**400: an OverflowError from isnan (a review)
                raise ValueError(f"rmse_so_far_n {short_repr(rmse_so_far_n)} is too large"
                                 " for a float; nothing was told") from None
            if math.isnan(value) or value < 0:
                # As tell refuses them: no RMSE is NaN or negative (taken without a word
                # until 2026-12-21; a review). math.inf (it diverged) and 0 are taken: the
                # stand-in below then counts 1.
                raise ValueError(f"rmse_so_far_n must be an RMSE >= 0 (N), math.inf or None,"
                                 f" got {rmse_so_far_n!r}; nothing was told")
        worst = max(self._complete_costs, default=0.0)
        if worst > 0:
            cost = self.cfg.abort_cost_factor * worst
        else:
            # No complete window to cap by yet: a stand-in, which follows the cap (factor
            # x the worst complete window so far) as complete windows come, so the cost's
            # unit does not matter.
            self._provisional.append(self.n_observations)
            if (rmse_so_far_n is not None and math.isfinite(rmse_so_far_n)
                    and rmse_so_far_n > 0):
                cost = float(rmse_so_far_n)
            else:
                cost = 1.0
        self._aborted.append(self.n_observations)
        self._tell(gains, cost)
        return cost

    @staticmethod
    def _time_unit(index: int) -> float:
        """Window count ``index`` as the time input: a 60-window print spans [0, 1]. A
        told window is stamped with the count including it, the next proposal asked at
        the count so far, the same value (:meth:`_tell`)."""
        return index / TIME_SCALE_WINDOWS

    @property
    def _log_cost(self) -> bool:
        """Whether the GP models ln(cost) (``cost_model = "log"``) rather than the cost."""
        return self.cfg.cost_model == "log"

    def _model_cost(self, cost: float) -> float:
        # Any cost > 0 (tell refuses 0 with the log cost): a floor here (1e-9, until
        # 2026-12-20) made costs in a small unit (RMSE in 1e-10 N) all alike.
        return math.log(cost) if self._log_cost else cost

    def _cost_of_model(self, y: float) -> float:
        return math.exp(y) if self._log_cost else y

    def seed_first(self, gains: Gains) -> None:
        """Make ``gains`` the first controller of the cold start's design (a relay
        autotune's result), in place of ``cfg.manual_gains``; the rest of the design
        follows it. Only before the first window is told."""
        if self.n_observations:
            raise RuntimeError("seed_first: the tuner has already been told a window")
        self._check_inside(gains)
        x = self.space.to_unit(gains)
        for design in (self._design, self._fallback):
            if design:
                design[0] = x

    # -- proposals ----------------------------------------------------------------------
    def _next_design(self) -> Gains | None:
        k = self.n_observations
        if k < len(self._design):
            return self.space.from_unit(self._design[k])
        if self.prior_dropped_at is not None:
            j = k - self.prior_dropped_at
            if j < len(self._fallback):
                return self.space.from_unit(self._fallback[j])
        return None

    def _drop_prior(self) -> None:
        """The guard rejected the earlier prints: tune the rest of this print on its own,
        starting with the cold start's design (the prior chose where to look, and it was
        wrong)."""
        self.prior_dropped_at = self.n_observations
        self._prior_X, self._prior_y = [], []

    def _guard(self) -> GuardKind:
        """The guard in force now. The calibration test judges the prior only while this
        print has at most ``n_initial`` windows of its own: that is when the prior decides
        where to look. Later the own windows dominate the joint model where they are, and a
        late, often marginal rejection of a prior that was good enough so far cost more than
        it saved (synthetic tasks: a helpful prior rejected at window 6 left the incumbent
        at 1.24× the optimum instead of 1.2× and 1.04×)."""
        kind = self.cfg.transfer_guard
        if kind == "calibration" and self.n_observations > self.cfg.n_initial:
            return "none"
        return kind

    def _data(self) -> tuple[np.ndarray, np.ndarray]:
        """All rows the GP sees: earlier prints' first, then this print's."""
        X = [*self._prior_X, *self._X]
        return np.array(X), np.array([*self._prior_y, *self._y])

    def _next_context(self) -> np.ndarray | None:
        """The fixed GP inputs of the next window: its time with the drift model, F_r with
        transfer, none otherwise."""
        if self.time_aware:
            return np.array([self._time_unit(self.n_observations)])
        return self._context

    def _suggest_args(self) -> tuple[Any, ...]:
        X, y = self._data()
        return (
            X, y, self.cfg.xi, self.cfg.n_candidates,
            restarts_for(self.cfg, len(y), self._theta is not None),
            self.seed * 100_003 + self.n_observations, self._theta, self._next_context(),
            self.n_observations if self.transfer else None, self._guard(),
            self._prior_theta, self.rule, self.time_aware,
            # Exploration steps are for a cold start, where EI alone was measured to settle
            # in the first basin it found; with transfer the earlier prints have explored.
            0.0 if self.transfer else self.cfg.explore_probability,
            self.length_scale_prior, self.cfg.drift_interaction,
            self.cfg.explore_on_repeat, self._incumbent, self.cfg.incumbent_margin,
            self._log_cost, self.cfg.judge_noise_floor, self.cfg.judge_drift_interaction,
            self._judge_theta,
            # The trust region is the earlier prints' explored region; once the guard has
            # dropped them (_drop_prior empties _prior_X) the print is tuned as a cold
            # start, on the whole box.
            self.cfg.transfer_trust_radius if self._prior_X else 0.0,
            self._scaling_space(), self._scale_exponent, self._gain_margin(),
            tuple(self._aborted),
        )

    def _accept(self, s: Suggestion) -> Gains:
        self._theta = s.theta
        if s.judge_theta is not None:
            self._judge_theta = s.judge_theta
        self._incumbent = s.incumbent_index
        self._incumbent_at_n = self.n_observations
        self._incumbent_by_trace = False
        self._incumbent_now = (s.incumbent_now if s.incumbent_now is not None
                               else s.incumbent_mean)
        self.last_ei = s.expected_improvement
        self.last_suggest_pid = s.pid
        self.last_prior_weight = s.prior_weight
        self._scale_exponent = s.scale_exponent
        if s.prior_theta is not None:
            self._prior_theta = s.prior_theta
        if self._guard() == "calibration" and s.prior_weight < MIN_WEIGHT and self._prior_X:
            # A failed calibration test is evidence against the prior as a whole: forget
            # it and explore as a cold start would, instead of exploiting the wrong place.
            self._drop_prior()
            design = self._next_design()
            if design is not None:
                return design
        return self.space.from_unit(s.x)

    def _forget_old_traces(self) -> None:
        """Keep the newest TRACES_KEPT traces: a service prints one endless "print" (a
        window every 10 s), and 240 kB a window grew without bound. A dropped window's
        normal equations stay in the model, summed under key -1 (it is identified from
        every window ever told); the judge then judges the kept windows' controllers."""
        while len(self._traces) > TRACES_KEPT:
            oldest = min(self._traces)
            trace = self._traces.pop(oldest)
            del self._trace_rmse[oldest]
            del self._trace_clamped[oldest]
            # Reduced by a step already, or (every step failing) here: a few ms.
            eq = self._equations.pop(oldest) if oldest in self._equations else None
            g, h = eq if eq is not None else normal_equations(trace)
            # Summed away with the weight it has now, among every window told with a
            # trace so far (tracemodel.window_weights; the sum then weighs 1). Counted
            # among the kept windows only, a service's endless cluster at the incumbent
            # added 1/121 a window to the sum without bound, and outweighed the print
            # again (a review): now each adds about 1/(its cluster's size so far).
            w = window_weights([oldest], np.array(self._X)[:, :self.space.dim],
                               self.cfg.trace_model_density_length, self._traced)[0]
            g, h = w * g, w * h
            if -1 in self._equations:
                g0, h0 = self._equations[-1]
                g, h = g0 + g, h0 + h
            self._equations[-1] = (g, h)

    def _trace_args(self) -> tuple[Any, ...]:
        # The controllers of the kept windows (all of a print up to TRACES_KEPT) and the
        # incumbent: a service's endless print would otherwise judge every window ever.
        first = min(self._traces) if self._traces else 0
        aborted = set(self._aborted)
        judged = [i for i in range(first, self.n_observations) if i not in aborted]
        inc = self._incumbent
        if inc is not None and 0 <= inc < first and inc not in aborted:
            judged.insert(0, inc)
        # Only the traces the step replays or has to reduce cross to the worker: all of
        # them were 29 MB of pickle a window, in the daemon's process, beside the ticks.
        windows = chosen_windows(self._trace_rmse, self._trace_clamped)
        needed = {*windows[0], *windows[1], *(i for i in self._traces
                                              if i not in self._equations)}
        return ({i: self._traces[i] for i in sorted(needed)}, dict(self._equations),
                np.array(self._X)[:, :self.space.dim], judged, self.space, self.rule,
                self.cfg.trace_model_candidates, self.seed * 100_003 + self.n_observations,
                self._incumbent if self._incumbent is not None and self._incumbent >= 0
                else None, self.cfg.trace_model_replay, windows,
                self.cfg.trace_model_density_length, list(self._traced))

    def _accept_trace(self, s: TraceSuggestion) -> Gains | None:
        """The trace step's proposal, or None when its model could judge no tried
        controller (every one unstable on it: a model of a few wild windows, each in a
        limit cycle the clamp held, 2026-12-21); the GP's step then proposes."""
        self._equations.update(s.equations)
        # This step ran, whether or not its proposal is taken: a design point served
        # after it carries no expected improvement, nor an earlier step's process.
        self.last_ei = None
        self.last_suggest_pid = s.pid
        if not math.isfinite(s.incumbent_log_cost):
            return None
        self._incumbent = s.incumbent_index
        self._incumbent_at_n = self.n_observations
        self._trace_rmse_n = math.exp(s.incumbent_log_cost)
        self._incumbent_by_trace = True
        return self.space.from_unit(s.x)

    def ask(self) -> Gains:
        """The next gains to deploy (computed inline)."""
        if self.trace_model_on:
            g = self._accept_trace(on_one_blas_thread(trace_suggest)(*self._trace_args()))
            if g is not None:
                return g
        design = self._next_design()
        if design is not None:
            return design
        return self._accept(suggest(*self._suggest_args()))

    async def ask_async(self, executor: Executor | None) -> Gains:
        """Like :meth:`ask`, with the GP numerics in ``executor`` (off the event loop)."""
        loop = asyncio.get_running_loop()
        if self.trace_model_on:
            t = await loop.run_in_executor(executor, trace_suggest, *self._trace_args())
            g = self._accept_trace(t)
            if g is not None:
                return g
        design = self._next_design()
        if design is not None:
            return design
        s = await loop.run_in_executor(executor, suggest, *self._suggest_args())
        return self._accept(s)

    # -- results ------------------------------------------------------------------------
    @on_one_blas_thread
    def best(self, refit: bool = True) -> Incumbent | None:
        """The incumbent: the tried gains with the lowest posterior-mean cost, unless the
        previous incumbent is within ``cfg.incumbent_margin`` of it (:func:`keep_incumbent`).

        ``refit`` fits the GP to all data told so far (tens of ms: keep it off an event
        loop that controls). Without it nothing is fitted: the incumbent of the last GP step
        is reused when it saw all data, else the lowest observed cost wins (as it does with
        fewer than three observations, when there is no model).
        """
        n = self.n_observations
        if not self._complete_costs:
            # Nothing has run a whole window: an aborted controller is no incumbent.
            return None
        fresh = (self._incumbent is not None and self._incumbent >= 0
                 and self.incumbent_current)
        if self.trace_model_on and refit:
            traces, equations, tried, judged, space, rule, *_, windows, density, among = (
                self._trace_args())
            last = (self._incumbent,) if self._incumbent is not None else ()
            j = on_one_blas_thread(trace_judge)(traces, equations, tried, judged, space,
                                                rule, self.cfg.trace_model_replay, windows[0],
                                                density, among, last)
            self._equations.update(j.equations)
            # (Every tried controller unstable on the model: the GP judges, below.)
            self._incumbent_by_trace = math.isfinite(j.incumbent_log_cost)
            if self._incumbent_by_trace:
                self._incumbent, self._incumbent_at_n = j.incumbent_index, n
                self._trace_rmse_n = math.exp(j.incumbent_log_cost)
        if self.trace_model_on and self._incumbent_by_trace and (refit or fresh):
            inc = self._incumbent
            assert inc is not None
            return Incumbent(self._gains[inc], inc, self._costs[inc], self._trace_rmse_n)
        if (n < 3 and not self.transfer) or (not refit and not fresh):
            i = deployable_argmin(without_aborted(np.array(self._y), self._aborted),
                                  np.array(self._X), self.rule)
            return Incumbent(self._gains[i], i, self._costs[i], self._costs[i])
        if refit:
            X, y = self._data()
            space = self._scaling_space()
            if space is not None and self._context is not None:
                X = scaled_rows(X, len(self._prior_X), space, self._scale_exponent,
                                float(self._context[-1]))
            prior_inputs = self.space.dim if self.length_scale_prior else 0
            model: FittedGp = (
                judge_model(X, y, self.seed, 0, self._judge_theta, prior_inputs)
                if separate_judge(self.time_aware, self.cfg.drift_interaction,
                                  self.cfg.judge_drift_interaction) else
                fit_gp(X, y, self.seed, 0, self._theta, self.time_aware, prior_inputs,
                       self.cfg.drift_interaction))
            if self.transfer and self._prior_X and self._guard() != "none":
                prior, self._prior_theta = prior_model(
                    X[: len(self._prior_X)], y[: len(self._prior_X)], self.seed, 0,
                    self._prior_theta)
                model, _ = guarded_model(model, prior, X, y, n, self._guard(), self.seed)
            self._incumbent, _, self._incumbent_now = judge_incumbent(
                model, np.array(self._X), self.space.dim, self._next_context(), self.rule,
                self.time_aware, self._incumbent, self.cfg.incumbent_margin,
                self._log_cost, self.cfg.judge_noise_floor, self._gain_margin(),
                self._aborted)
            self._incumbent_at_n = n
        inc = self._incumbent
        assert inc is not None
        predicted = self._cost_of_model(self._incumbent_now)
        if self.transfer:
            assert self.reference_n is not None
            predicted *= self.reference_n  # the model's cost is RMSE / F_r
        return Incumbent(self._gains[inc], inc, self._costs[inc], predicted)
