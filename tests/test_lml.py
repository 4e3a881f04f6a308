"""The vectorised marginal likelihood (fcpd.tuner.lml) against scikit-learn's."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

from fcpd.tuner.gp import MapGaussianProcessRegressor, fit_gp, make_kernel
from fcpd.tuner.lml import MarginalLikelihood, structure_of


@pytest.mark.parametrize(("dim", "time_aware", "interaction", "n"), [
    (4, False, False, 12),   # cold start without the drift model
    (5, False, False, 60),   # transfer: gains + F_r
    (5, True, False, 25),    # drift model, additive
    (5, True, True, 40),     # drift model with the gains x time interaction
])
def test_value_and_gradient_match_scikit_learn(dim: int, time_aware: bool,
                                               interaction: bool, n: int) -> None:
    rng = np.random.default_rng(dim * 100 + n)
    X, y = rng.random((n, dim)), rng.normal(size=n)
    kernel = make_kernel(dim, time_aware, interaction)
    reference = GaussianProcessRegressor(kernel=kernel, optimizer=None, alpha=1e-10).fit(X, y)
    structure = structure_of(kernel, dim)
    assert structure is not None
    fast = MarginalLikelihood(X, y, structure, 1e-10)
    for _ in range(5):
        theta = kernel.theta + rng.normal(0.0, 0.7, len(kernel.theta))
        want, want_grad = reference.log_marginal_likelihood(theta, eval_gradient=True)
        got = fast(theta)
        assert isinstance(got, tuple)
        assert got[0] == pytest.approx(want, rel=1e-10)
        np.testing.assert_allclose(got[1], want_grad, rtol=1e-8, atol=1e-9)
        assert fast(theta, eval_gradient=False) == pytest.approx(want, rel=1e-10)


def test_other_kernels_are_not_claimed() -> None:
    assert structure_of(ConstantKernel() * RBF(np.ones(3)) + WhiteKernel(), 3) is None
    assert structure_of(ConstantKernel() * Matern(np.ones(3), nu=1.5) + WhiteKernel(), 3) is None
    assert structure_of(ConstantKernel() * Matern(np.ones(3), nu=2.5), 3) is None  # no noise
    assert structure_of(ConstantKernel() * Matern(1.0, nu=2.5) + WhiteKernel(), 3) is None


def test_not_positive_definite_is_minus_infinity() -> None:
    X = np.zeros((4, 2))  # identical rows, and noise far below the jitter's reach
    kernel = make_kernel(2)
    structure = structure_of(kernel, 2)
    assert structure is not None
    theta = kernel.theta.copy()
    theta[structure.noise] = -80.0
    value, grad = MarginalLikelihood(X, np.arange(4.0), structure, 0.0)(theta)  # type: ignore[misc]
    assert value == -np.inf
    assert not grad.any()


def test_fit_finds_the_same_optimum_as_scikit_learn() -> None:
    """A whole MAP fit with restarts through the fast path lands where the same fit through
    scikit-learn's kernel objects does."""
    rng = np.random.default_rng(3)
    X = rng.random((20, 5))
    X[:, -1] = np.arange(20) / 60
    y = np.log(0.03 * (1 + 5 * ((X[:, :4] - 0.4) ** 2).sum(axis=1))) + rng.normal(0, 0.05, 20)
    fast = fit_gp(X, y, seed=1, n_restarts=2, warm_theta=None, time_aware=True,
                  prior_inputs=4, interaction=True)

    class Slow(MapGaussianProcessRegressor):
        def _likelihood(self, theta, eval_gradient, clone_kernel):  # type: ignore[no-untyped-def]
            return GaussianProcessRegressor.log_marginal_likelihood(
                self, theta, eval_gradient, clone_kernel)

    y_n = (y - y.mean()) / y.std()
    slow = Slow(kernel=make_kernel(5, True, True), normalize_y=False, n_restarts_optimizer=2,
                random_state=1, alpha=1e-10)
    slow.prior_inputs = 4
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # bounds reached, as in fit_gp
        slow.fit(X, y_n)
    np.testing.assert_allclose(fast.theta, slow.kernel_.theta, rtol=1e-5, atol=1e-5)


def test_a_kernel_it_does_not_claim_is_fitted_by_scikit_learn() -> None:
    rng = np.random.default_rng(5)
    X, y = rng.random((15, 2)), rng.normal(size=15)
    kernel = ConstantKernel() * RBF(np.ones(2)) + WhiteKernel()
    gp = MapGaussianProcessRegressor(kernel=kernel, normalize_y=False, random_state=0,
                                     alpha=1e-10)
    gp.prior_inputs = 0
    gp.fit(X, y)
    reference = GaussianProcessRegressor(kernel=kernel, normalize_y=False, random_state=0,
                                         alpha=1e-10).fit(X, y)
    np.testing.assert_allclose(gp.kernel_.theta, reference.kernel_.theta)
