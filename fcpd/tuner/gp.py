"""The GP surrogate: scikit-learn's regressor with a Matern-5/2 ARD kernel plus white noise.

Hyperparameters come from maximising the log marginal likelihood plus a weak log-normal
prior on the gains' length scales (a MAP fit; L-BFGS-B with a bounded number of restarts,
warm-started from the previous fit). Predictions are made on the
*latent* function: the white-noise term is left out of the predictive variance, so EI is not
fooled into exploring where it only sees measurement noise.
"""

from __future__ import annotations

import functools
import math
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ParamSpec, TypeVar

import numpy as np
from scipy.linalg import solve_triangular
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Kernel, Matern, WhiteKernel

from fcpd.tuner.lml import MarginalLikelihood, structure_of

_P = ParamSpec("_P")
_R = TypeVar("_R")
# One limit for the whole process, held while any call is under way: threadpoolctl's limit
# is per process, and with a context per call, two calls that overlapped (ask_async's
# step in a thread beside best() on the caller's) left the process on one thread when
# the first to start ended first (found by review).
_blas_lock = threading.Lock()
_blas: Any = None  # threadpoolctl's controller, made at the first call
_blas_limit: Any = None  # the limit in force while _blas_users > 0
_blas_users = 0


def on_one_blas_thread(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """``fn`` with BLAS held to one thread while it runs, and the caller's setting back
    once no such call is under way, as scikit-learn's KMeans does in its fit. The GP's
    matrices (a few hundred rows at most) gain nothing from more threads: a second one
    doubled the CPU a tuning run costs for the same wall time (40 windows of the Python
    API, 2.5-3.3 s of CPU with one thread, 5.3-6.1 s with two, 2026-12-21), and on a
    loaded machine an outside harness measured 6-9 times the CPU. The daemon's worker and
    its virtual-time runs held one thread already. OpenBLAS (pthreads) may ignore a
    change of its thread count made from another thread once the main thread has set a
    count itself, so a step in a thread executor can then run on the caller's setting
    (docs/tuner.md, "BLAS threads")."""

    @functools.wraps(fn)
    def limited(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        global _blas, _blas_limit, _blas_users  # noqa: PLW0603 - one limit per process
        with _blas_lock:
            if _blas is None:
                from threadpoolctl import ThreadpoolController

                _blas = ThreadpoolController()  # after numpy and scipy loaded their BLAS
            if _blas_users == 0:
                _blas_limit = _blas.limit(limits=1, user_api="blas")
            _blas_users += 1
        try:
            return fn(*args, **kwargs)
        finally:
            with _blas_lock:
                _blas_users -= 1
                if _blas_users == 0:
                    _blas_limit.restore_original_limits()
                    _blas_limit = None

    return limited

# An input a kernel component must not depend on gets a length scale pinned this far above
# the unit cube (and the time axis' span), which makes the component constant along it.
_IGNORED_LENGTH_SCALE = (1e4, 1e5)
# The time component may only vary slowly, as a sensor's zero drift does: its length scale
# is at least this (in units of a 60-window print, so 18 windows), so that it cannot
# explain a quick run of costs by time alone. (Raising the floor from 3 windows to 18 did
# not cure the one stationary synthetic print that ended at 2.96x its optimum with the time
# component and 1.02x without: docs/tuner.md gives that cost of the drift model.)
TIME_MIN_LENGTH_SCALE = 0.3
# With the gains × time interaction (drift_interaction) the gains component's time length
# scale starts here: at the pinned value the likelihood is flat along it and a warm-started
# fit never leaves (measured: 0.2 N seed 15 kept 3.7e4 for 50 windows).
INTERACTION_START_LENGTH_SCALE = 3.0
# Bounds of a length scale the fit may choose (the gains', and F_r's in transfer mode).
_FREE_LENGTH_SCALE = (1e-2, 1e1)
# The prior on those length scales: ln ℓ ~ N(ln 0.5, 1²), so ℓ within 0.18–1.4 of the
# unit cube at ±1σ. With ten or so windows the plain maximum-likelihood fit ran the length
# scales of Ki and Kd to the upper bound (10: "these gains do not matter"), and EI then
# sent the next windows to arbitrary corners of Kd and Kdd (0.3 N, seeds 9 and 18: stuck
# at Kd = 100 or Kdd = 100 for 40 windows, docs/tuner.md).
LENGTH_SCALE_PRIOR_MEDIAN = 0.5
LENGTH_SCALE_PRIOR_SIGMA = 1.0


class MapGaussianProcessRegressor(GaussianProcessRegressor):  # type: ignore[misc]
    """scikit-learn's GP regressor whose fit maximises the log marginal likelihood plus the
    log-normal prior on the free length scales (``LENGTH_SCALE_PRIOR_*``) of the first
    ``prior_inputs`` inputs (all when None, none when 0): the gains, not F_r or time."""

    prior_inputs: int | None = None

    def _prior_mask(self, kernel: Kernel) -> np.ndarray:
        mask: list[bool] = []
        for h in kernel.hyperparameters:
            if h.fixed:
                continue
            bounds = np.atleast_2d(h.bounds)
            for k in range(h.n_elements):
                lo, hi = bounds[k] if len(bounds) > 1 else bounds[0]
                mask.append("length_scale" in h.name and (lo, hi) == _FREE_LENGTH_SCALE
                            and (self.prior_inputs is None or k < self.prior_inputs))
        return np.array(mask)

    def log_marginal_likelihood(
        self, theta: np.ndarray | None = None, eval_gradient: bool = False,
        clone_kernel: bool = True,
    ) -> float | tuple[float, np.ndarray]:
        """The log marginal likelihood plus the log prior (up to a constant) at ``theta``.

        For the kernels :func:`make_kernel` builds the likelihood is computed by
        :class:`fcpd.tuner.lml.MarginalLikelihood` (same value, 2–5× faster); any other
        kernel goes through scikit-learn's."""
        if theta is None:
            # The stored value of the fit, which already holds the prior.
            return float(super().log_marginal_likelihood(None, eval_gradient, clone_kernel))
        out = self._likelihood(np.asarray(theta), eval_gradient, clone_kernel)
        # The mask depends on the kernel's structure and bounds only, which a fit keeps;
        # building it walks the kernel's hyperparameters, too slow for every evaluation.
        mask = self.__dict__.get("_mask")
        if mask is None:
            mask = self._mask = self._prior_mask(self.kernel)
        d = (np.asarray(theta) - math.log(LENGTH_SCALE_PRIOR_MEDIAN)) * mask
        log_prior = -0.5 * float(d @ d) / LENGTH_SCALE_PRIOR_SIGMA**2
        if eval_gradient:
            lml, grad = out
            return float(lml) + log_prior, np.asarray(grad) - d / LENGTH_SCALE_PRIOR_SIGMA**2
        return float(out) + log_prior

    def _likelihood(self, theta: np.ndarray, eval_gradient: bool, clone_kernel: bool) -> Any:
        # Built once per training set: a fit calls this ~40 times per L-BFGS run on the same
        # X_train_, so the per-input squared differences are shared by all evaluations.
        cached = self.__dict__.get("_fast")
        if cached is None or cached[0] is not self.X_train_:
            structure = structure_of(self.kernel, self.X_train_.shape[1])
            fast = (None if structure is None or np.ndim(self.y_train_) != 1
                    or not np.isscalar(self.alpha) else
                    MarginalLikelihood(self.X_train_, self.y_train_, structure,
                                       float(np.asarray(self.alpha, dtype=float))))
            cached = self._fast = (self.X_train_, fast)
        fast = cached[1]
        if fast is None:
            return super().log_marginal_likelihood(theta, eval_gradient, clone_kernel)
        return fast(theta, eval_gradient)


def make_kernel(dim: int, time_aware: bool = False, interaction: bool = False) -> Kernel:
    """constant × Matern(ν=2.5, one length scale per input) + white noise, on [0, 1]^dim.

    ``time_aware``: the last input is the window's time in the print, and the latent
    function is the sum of a component of the other inputs (the gains, and the reference
    in transfer mode) and a component of time alone, each a constant × Matern-5/2. A slow
    change that moves every controller's cost together (the sensor's zero drifting under a
    fixed reference) goes to the time component instead of being read as a difference
    between the controllers that happened to run early and late.

    ``interaction`` (time-aware only): the gains component depends on time too, with a
    length scale of at least ``TIME_MIN_LENGTH_SCALE``, so the drift may also change the
    landscape's shape slowly (move the stability edge), not only its level.
    """
    if not time_aware:
        return ConstantKernel(1.0, (1e-2, 1e2)) * Matern(
            length_scale=np.full(dim, 0.3), length_scale_bounds=_FREE_LENGTH_SCALE, nu=2.5
        ) + WhiteKernel(1e-2, (1e-6, 1.0))
    free, pinned = _FREE_LENGTH_SCALE, _IGNORED_LENGTH_SCALE
    gains_time = (TIME_MIN_LENGTH_SCALE, pinned[1]) if interaction else pinned
    gains_bounds = np.array([free] * (dim - 1) + [gains_time])
    time_bounds = np.array([pinned] * (dim - 1) + [(TIME_MIN_LENGTH_SCALE, 2e1)])
    gains = ConstantKernel(1.0, (1e-2, 1e2)) * Matern(
        length_scale=np.append(np.full(dim - 1, 0.3),
                               INTERACTION_START_LENGTH_SCALE if interaction else 3e4),
        length_scale_bounds=gains_bounds, nu=2.5)
    time = ConstantKernel(0.1, (1e-3, 1e1)) * Matern(
        length_scale=np.append(np.full(dim - 1, 3e4), 1.0),
        length_scale_bounds=time_bounds, nu=2.5)
    return gains + time + WhiteKernel(1e-2, (1e-6, 1.0))


# Rows per block when predicting many points at once.
PREDICT_BLOCK = 512


@dataclass
class FittedGp:
    """A fitted GP with the standardisation of its targets, predicting the latent function."""

    gp: GaussianProcessRegressor
    y_mean: float
    y_std: float
    time_aware: bool = False
    interaction: bool = False  # the gains component depends on time (make_kernel)

    @property
    def theta(self) -> np.ndarray:
        """Fitted log-hyperparameters (for warm-starting the next fit)."""
        return np.asarray(self.gp.kernel_.theta)

    @property
    def noise_std(self) -> float:
        """Fitted observation-noise std in the units of y."""
        return float(np.sqrt(self.gp.kernel_.k2.noise_level)) * self.y_std

    def predict_level(self, X: np.ndarray) -> np.ndarray:
        """Posterior mean of the whole latent function at the rows of ``X`` (time included
        when time-aware): what the model expects a window run there, then, to cost."""
        gp = self.gp
        mean = gp.kernel_.k1(X, gp.X_train_) @ gp.alpha_
        out: np.ndarray = mean * self.y_std + self.y_mean
        return out

    def predict_mean(self, X: np.ndarray) -> np.ndarray:
        """The latent posterior mean of :meth:`predict` alone, without the std's
        triangular solve (comparing tried controllers needs no std)."""
        gp = self.gp
        latent = gp.kernel_.k1.k1 if self.time_aware else gp.kernel_.k1
        out = np.empty(len(X))
        for a in range(0, len(X), PREDICT_BLOCK):
            rows = X[a:a + PREDICT_BLOCK]
            out[a:a + len(rows)] = latent(rows, gp.X_train_) @ gp.alpha_
        result: np.ndarray = out * self.y_std + self.y_mean
        return result

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latent posterior mean and std at the rows of ``X``, in the units of y.

        Time-aware: of the gains component alone (its posterior given all rows), so
        controllers tried at different times compare as if run at the same time; the
        time column of ``X`` is then ignored, unless the kernel has the gains × time
        interaction (then the component is the landscape at that time).
        """
        gp = self.gp
        latent = gp.kernel_.k1.k1 if self.time_aware else gp.kernel_.k1
        mean, std = np.empty(len(X)), np.empty(len(X))
        # In blocks: 2560 EI candidates against 500 points held several 10 MB matrices at
        # once (peak RSS 201 MB in transfer mode at n = 500, 150 MB in blocks).
        for a in range(0, len(X), PREDICT_BLOCK):
            rows = X[a:a + PREDICT_BLOCK]
            K_trans = latent(rows, gp.X_train_)
            mean[a:a + len(rows)] = K_trans @ gp.alpha_
            v = solve_triangular(gp.L_, K_trans.T, lower=True, check_finite=False)
            var = latent.diag(rows) - np.einsum("ij,ij->j", v, v)
            std[a:a + len(rows)] = np.sqrt(np.maximum(var, 1e-18))
        return mean * self.y_std + self.y_mean, std * self.y_std


# Hyperparameters are fitted on at most this many points (a seeded subsample); the
# posterior then conditions on all of them. Likelihood optimisation costs O(n³) per step
# and dominates `suggest` beyond ~100 points, while the length scales it finds barely
# change with more data.
FIT_SUBSAMPLE_N = 80


def condition(X: np.ndarray, y: np.ndarray, like: FittedGp,
              extra_noise: np.ndarray | None = None) -> FittedGp:
    """The posterior on (X, y) with ``like``'s hyperparameters and target scaling (no fit).

    ``extra_noise`` adds a per-row noise variance (in standardised units): the transfer
    guard uses it to trust earlier prints' rows less than this print's own.
    """
    y_n = (y - like.y_mean) / like.y_std
    alpha = 1e-10 if extra_noise is None else 1e-10 + extra_noise
    gp = GaussianProcessRegressor(kernel=like.gp.kernel_, normalize_y=False, optimizer=None,
                                  alpha=alpha).fit(X, y_n)
    return FittedGp(gp=gp, y_mean=like.y_mean, y_std=like.y_std, time_aware=like.time_aware,
                    interaction=like.interaction)


def with_noise_floor(model: FittedGp, floor_std: float) -> FittedGp:
    """``model`` with its observation noise raised to at least ``floor_std`` (in the units
    of y) and every other hyperparameter kept: the posterior on the same rows, which
    follows each row's own target less and its neighbours' more. No fit."""
    kernel = model.gp.kernel_
    floor = (floor_std / model.y_std) ** 2
    if kernel.k2.noise_level >= floor:
        return model
    kernel = kernel.clone_with_theta(kernel.theta)
    kernel.k2.noise_level = floor
    # alpha carries the transfer guard's per-row extra noise (condition), if any.
    gp = GaussianProcessRegressor(kernel=kernel, normalize_y=False, optimizer=None,
                                  alpha=model.gp.alpha).fit(model.gp.X_train_,
                                                            model.gp.y_train_)
    return FittedGp(gp=gp, y_mean=model.y_mean, y_std=model.y_std,
                    time_aware=model.time_aware, interaction=model.interaction)


def condition_theta(X: np.ndarray, y: np.ndarray, theta: np.ndarray,
                    time_aware: bool = False) -> FittedGp:
    """The posterior on (X, y), targets standardised on y, with given hyperparameters."""
    y_mean = float(np.mean(y))
    y_std = float(np.std(y)) or 1.0
    kernel = make_kernel(X.shape[1], time_aware).clone_with_theta(theta)
    gp = GaussianProcessRegressor(kernel=kernel, normalize_y=False, optimizer=None,
                                  alpha=1e-10).fit(X, (y - y_mean) / y_std)
    return FittedGp(gp=gp, y_mean=y_mean, y_std=y_std, time_aware=time_aware)


def fit_gp(
    X: np.ndarray, y: np.ndarray, seed: int, n_restarts: int, warm_theta: np.ndarray | None,
    time_aware: bool = False, prior_inputs: int | None = 0, interaction: bool = False,
) -> FittedGp:
    """Fit the GP to ``X`` (rows in the unit cube) and ``y`` by maximum a posteriori: the
    marginal likelihood and the length-scale prior on the first ``prior_inputs`` inputs
    (None: all; 0, the default: none, which is plain maximum likelihood).

    ``time_aware``: the last column of ``X`` is time; ``interaction``: the gains
    component depends on it too (see :func:`make_kernel`).
    """
    y_mean = float(np.mean(y))
    y_std = float(np.std(y)) or 1.0
    y_n = (y - y_mean) / y_std
    interaction = interaction and time_aware
    kernel = make_kernel(X.shape[1], time_aware, interaction)
    if warm_theta is not None and warm_theta.shape == kernel.theta.shape:
        kernel = kernel.clone_with_theta(warm_theta)
    gp = MapGaussianProcessRegressor(
        kernel=kernel,
        normalize_y=False,
        n_restarts_optimizer=n_restarts,
        random_state=seed % 2**32,  # sklearn takes a 32-bit seed; derived seeds may be larger
        alpha=1e-10,
    )
    gp.prior_inputs = prior_inputs
    with warnings.catch_warnings():
        # A hyperparameter at its bound is expected with few points; the fit is still usable.
        warnings.simplefilter("ignore", ConvergenceWarning)
        if len(X) <= FIT_SUBSAMPLE_N:
            gp.fit(X, y_n)
        else:
            # The newest points always take part (they are this print's); the rest of the
            # subsample is drawn at random from the older ones.
            rng = np.random.default_rng(seed)
            newest = np.arange(len(X) - FIT_SUBSAMPLE_N // 2, len(X))
            older = rng.choice(len(X) - len(newest), FIT_SUBSAMPLE_N - len(newest),
                               replace=False)
            sub = np.concatenate([older, newest])
            gp.fit(X[sub], y_n[sub])
            gp = GaussianProcessRegressor(kernel=gp.kernel_, normalize_y=False,
                                          optimizer=None, alpha=1e-10).fit(X, y_n)
    return FittedGp(gp=gp, y_mean=y_mean, y_std=y_std, time_aware=time_aware,
                    interaction=interaction)
