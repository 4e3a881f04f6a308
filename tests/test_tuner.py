"""GP + EI tuner: EI's formula, the latent GP, the incumbent, and minimisation of functions
with known minima."""

from __future__ import annotations

import asyncio
import math
import multiprocessing
import os
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor

import numpy as np
import pytest

from fcpd.config import BoundsConfig, GainsConfig, TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner import PriorTrial, Tuner
from fcpd.tuner.acquisition import expected_improvement
from fcpd.tuner.gp import fit_gp
from fcpd.tuner.space import SearchSpace


def test_expected_improvement_matches_monte_carlo() -> None:
    rng = np.random.default_rng(0)
    mean, std, best, xi = np.array([0.2, 0.5, 1.0]), np.array([0.3, 0.1, 0.5]), 0.4, 1e-3
    draws = rng.normal(mean, std, size=(400_000, 3))
    mc = np.maximum(best - draws - xi, 0.0).mean(axis=0)
    assert expected_improvement(mean, std, best, xi) == pytest.approx(mc, rel=0.01)


def test_expected_improvement_without_uncertainty_is_the_plain_improvement() -> None:
    ei = expected_improvement(np.array([0.1, 0.9]), np.array([1e-12, 1e-12]), 0.5, 0.0)
    assert ei == pytest.approx([0.4, 0.0], abs=1e-9)


def test_gp_predicts_latent_function_without_the_noise() -> None:
    rng = np.random.default_rng(1)
    X = rng.random((40, 4))
    truth = np.sin(3 * X[:, 0]) + X[:, 1] ** 2
    y = truth + rng.normal(0, 0.1, 40)
    model = fit_gp(X, y, seed=0, n_restarts=2, warm_theta=None)
    assert model.noise_std == pytest.approx(0.1, rel=0.5)
    mean, std = model.predict(X)
    # Latent std at the data is well below the noise level: the noise is not "uncertainty"
    # about the function that EI should pay to explore.
    assert np.median(std) < model.noise_std
    assert np.sqrt(np.mean((mean - truth) ** 2)) < 0.1


@pytest.mark.parametrize(("time_aware", "interaction"), [(False, False), (True, False),
                                                         (True, True)])
def test_predict_mean_is_predicts_mean_exactly(time_aware: bool, interaction: bool) -> None:
    # The incumbent is judged with predict_mean; it must be the very mean EI sees, block
    # boundaries included (PREDICT_BLOCK = 512 rows).
    rng = np.random.default_rng(2)
    X = rng.random((30, 5))
    y = np.sin(3 * X[:, 0]) + 0.5 * X[:, 4] + rng.normal(0, 0.1, 30)
    model = fit_gp(X, y, seed=0, n_restarts=0, warm_theta=None, time_aware=time_aware,
                   interaction=interaction)
    rows = rng.random((1100, 5))
    assert np.array_equal(model.predict_mean(rows), model.predict(rows)[0])


def test_space_maps_bounds_to_unit_cube_and_back() -> None:
    space = SearchSpace(BoundsConfig(), 0.0)
    g = Gains(kp=25.0, ki=0.0, kd=100.0, kdd=50.0)
    assert space.to_unit(g) == pytest.approx([0.5, 0.0, 1.0, 0.5])
    assert space.from_unit(space.to_unit(g)) == g


def quadratic_cost(space: SearchSpace, centre: np.ndarray, rng: np.random.Generator,
                   gains: Gains) -> float:
    x = space.to_unit(gains)
    return 0.03 * (1.0 + 20.0 * float(np.sum((x - centre) ** 2))) * math.exp(
        rng.normal(0, 0.02)
    )


def test_tuner_finds_the_minimum_of_a_noisy_bowl() -> None:
    cfg = TunerConfig(initial="random")
    tuner = Tuner(cfg, seed=3)
    centre = np.array([0.4, 0.7, 0.2, 0.1])
    rng = np.random.default_rng(3)
    costs = []
    for _ in range(25):
        g = tuner.ask()
        cost = quadratic_cost(tuner.space, centre, rng, g)
        costs.append(cost)
        tuner.tell(g, cost)
    best = tuner.best()
    assert best is not None
    true_best = 0.03 * (1.0 + 20.0 * float(np.sum((tuner.space.to_unit(best.gains) - centre) ** 2)))
    # Within 10 % of the optimum (0.03) after 25 noisy evaluations; the best of 25 random
    # points is a median 2.8x the optimum on this bowl (200 seeds).
    assert true_best < 0.033
    assert min(costs[:5]) > 0.033  # the initial design alone did not get there


def test_incumbent_is_chosen_by_posterior_mean_not_the_luckiest_window() -> None:
    tuner = Tuner(TunerConfig(), seed=0)
    a = Gains(kp=20.0, ki=30.0, kd=10.0, kdd=0.0)
    b = Gains(kp=40.0, ki=10.0, kd=80.0, kdd=90.0)
    for cost in (0.030, 0.031, 0.029, 0.030, 0.030):
        tuner.tell(a, cost)
    for cost in (0.040, 0.041, 0.027, 0.039, 0.040):  # one lucky window at B
        tuner.tell(b, cost)
    best = tuner.best()
    assert best is not None
    assert best.gains == a
    assert 0.028 < best.predicted_cost < 0.032


def test_first_controller_is_the_manual_one_then_design_points_in_bounds() -> None:
    manual = GainsConfig(kp=12.0, ki=3.0, kd=4.0, kdd=5.0)
    tuner = Tuner(TunerConfig(manual_gains=manual, n_initial=4), seed=2)
    first = tuner.ask()
    assert first == Gains(12.0, 3.0, 4.0, 5.0)
    tuner.tell(first, 0.2)
    for _ in range(4):
        g = tuner.ask()
        assert 0 <= g.kp <= 50 and 0 <= g.ki <= 50 and 0 <= g.kd <= 100 and 0 <= g.kdd <= 100
        tuner.tell(g, 0.1)


@pytest.mark.parametrize("cost", [math.nan, -0.1, -math.inf])
def test_tell_refuses_costs_that_say_nothing(cost: float) -> None:
    tuner = Tuner(TunerConfig(), seed=0)
    tuner.tell(Gains(1, 1, 1, 1), 0.05)
    # With the log cost 0 is refused too, and the message says > 0 (it said >= 0).
    with pytest.raises(ValueError, match=r"cost must be a number > 0.*nothing was told"):
        tuner.tell(Gains(2, 2, 2, 2), cost)
    linear = Tuner(TunerConfig(cost_model="linear"), seed=0)
    with pytest.raises(ValueError, match=r"cost must be a number >= 0.*nothing was told"):
        linear.tell(Gains(2, 2, 2, 2), cost)
    assert tuner.n_observations == 1


@pytest.mark.parametrize("gains", [(20.0, 20.0, 10.0, 0.0), np.array([20.0, 20, 10, 0])])
def test_tell_names_gains_that_are_not_gains(gains: object) -> None:
    # A tuple or an array failed deep inside with "'tuple' object has no attribute
    # 'as_tuple'" (an outside review of the Python API).
    tuner = Tuner(TunerConfig(), seed=0)
    for tell in (lambda: tuner.tell(gains, 0.05),  # type: ignore[arg-type]
                 lambda: tuner.tell(gains, math.inf),  # type: ignore[arg-type]
                 lambda: tuner.tell_aborted(gains)):  # type: ignore[arg-type]
        with pytest.raises(TypeError, match=r"gains must be fcpd.loop.gains.Gains\(kp, ki,"
                           r" kd, kdd\), got .*Gains\(\*values\); nothing was told"):
            tell()
    assert tuner.n_observations == 0


@pytest.mark.parametrize(("gains", "named"), [
    (Gains(60.0, 1.0, 1.0, 1.0), r"kp = 60 outside \[0, 50\]"),
    (Gains(1.0, 1.0, 1.0, -2.0), r"kdd = -2 outside \[0, 100\]"),
    (Gains(1.0, math.nan, 1.0, 1.0), r"ki = nan outside \[0, 50\]"),
])
def test_tell_refuses_gains_outside_the_search_box(gains: Gains, named: str) -> None:
    # Clipped onto the box's face, the cost would be filed under gains that never ran.
    tuner = Tuner(TunerConfig(), seed=0)
    tuner.tell(Gains(1, 1, 1, 1), 0.05)
    for tell in (lambda: tuner.tell(gains, 0.05), lambda: tuner.tell(gains, math.inf),
                 lambda: tuner.tell_aborted(gains, 0.5)):
        with pytest.raises(ValueError, match=rf"outside the search box: {named}.*nothing"):
            tell()
    assert tuner.n_observations == 1 and tuner._complete_costs == [0.05]
    # On the bound, and off it by rounding only, is inside.
    tuner.tell(Gains(50.0, 0.0, 100.0 + 1e-8, 0.0), 0.06)
    assert tuner.n_observations == 2


def test_seed_first_refuses_gains_outside_the_search_box() -> None:
    tuner = Tuner(TunerConfig(initial="relay"), seed=0)
    with pytest.raises(ValueError, match=r"kd = 101 outside"):
        tuner.seed_first(Gains(10.0, 10.0, 101.0, 0.0))
    # The relay's warm-up gains (its fallback) are still first.
    assert tuner.ask() == Gains(5.0, 10.0, 0.0, 0.0)


def test_tell_takes_an_infinite_cost_as_a_diverged_window() -> None:
    # An external plant whose simulation blew up reports inf: it is told as an aborted
    # window (capped at abort_cost_factor x the worst complete window), not refused.
    cfg = TunerConfig()
    tuner = Tuner(cfg, seed=0)
    tuner.tell(Gains(1, 1, 1, 1), 0.05)
    tuner.tell(Gains(2, 2, 2, 2), 0.08)
    tuner.tell(Gains(50, 50, 100, 100), math.inf)
    assert tuner.n_observations == 3
    assert tuner._costs[-1] == pytest.approx(cfg.abort_cost_factor * 0.08)
    assert math.isfinite(tuner.ask().kp)  # the model fits: the cap is a finite cost


def _drive(tuner: Tuner, n: int, pool: Executor | None) -> list[Gains]:
    space = tuner.space
    rng = np.random.default_rng(9)
    centre = np.array([0.5, 0.5, 0.5, 0.5])
    out = []
    for _ in range(n):
        g = asyncio.run(tuner.ask_async(pool)) if pool is not None else tuner.ask()
        out.append(g)
        tuner.tell(g, quadratic_cost(space, centre, rng, g))
    return out


def test_same_seed_same_proposals_inline_in_a_thread_or_in_a_worker_process() -> None:
    cfg = TunerConfig(n_initial=2)
    inline = _drive(Tuner(cfg, seed=4), 6, None)
    again = _drive(Tuner(cfg, seed=4), 6, None)
    with ThreadPoolExecutor(1) as threads:
        in_thread = _drive(Tuner(cfg, seed=4), 6, threads)
    # The daemon's own worker: a forkserver process.
    ctx = multiprocessing.get_context("forkserver")
    with ProcessPoolExecutor(1, mp_context=ctx) as procs:
        worker = Tuner(cfg, seed=4)
        in_process = _drive(worker, 6, procs)
    assert worker.last_suggest_pid not in (None, os.getpid())
    assert inline == again == in_thread == in_process


def test_the_cost_s_unit_changes_no_proposal_and_no_incumbent() -> None:
    # An outside harness may report RMSE in mN, or RMSE / F_r: with the log cost, the
    # standardised targets, ξ and the margin in ln units and the abort cap relative to
    # the worst window, every decision is the same whatever the unit. Not bit for bit: the
    # fits' L-BFGS stops at a tolerance, so proposals differ by up to 2e-4 of the unit
    # cube here (with cost_model = "linear", whose ξ is in the cost's unit, by 0.03-0.46).
    def drive(unit: float) -> tuple[np.ndarray, Tuner]:
        tuner = Tuner(TunerConfig(), seed=5)
        rng = np.random.default_rng(5)
        centre = np.array([0.45, 0.3, 0.1, 0.05])
        asked = []
        for i in range(10):
            g = tuner.ask()
            asked.append(tuner.space.to_unit(g))
            cost = quadratic_cost(tuner.space, centre, rng, g)
            tuner.tell(g, math.inf if i == 6 else unit * cost)  # window 7 diverged
        return np.array(asked), tuner

    base, base_tuner = drive(1.0)
    best = base_tuner.best()
    assert best is not None
    # 1e-12: costs below 1e-9 were floored there before the log, so all were alike.
    for unit in (1e3, 1e-2, 1e-12):
        asked, tuner = drive(unit)
        assert np.array_equal(asked[:5], base[:5])  # the manual gains and the design
        assert np.abs(asked - base).max() < 2e-3
        other = tuner.best()
        assert other is not None and other.index == best.index
        assert other.predicted_cost == pytest.approx(unit * best.predicted_cost, rel=1e-3)


def test_a_cost_that_is_not_a_number_is_refused_and_one_of_numpy_s_comes_back_a_float(
) -> None:
    no_prior: list[PriorTrial] = []
    tuner = Tuner(TunerConfig(), seed=5, prior=iter(no_prior))  # any iterable prior
    g = tuner.ask()
    with pytest.raises(ValueError, match="cost must be a number, got True"):
        tuner.tell(g, True)  # was told as a cost of 1
    with pytest.raises(ValueError, match=r"cost must be a number, got '0\.03'"):
        tuner.tell(g, "0.03")  # type: ignore[arg-type]
    for odd in (0.03 + 1j, np.complex128(0.03), np.array([0.03])):
        with pytest.raises(ValueError, match="cost must be a number"):
            tuner.tell(g, odd)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="too large for a float"):
        tuner.tell(g, 10**400)
    from decimal import Decimal as Dec

    with pytest.raises(ValueError, match="too large for a float"):
        tuner.tell(g, Dec("1e400"))  # type: ignore[arg-type]  # was told as diverged
    tuner.tell(g, np.float64(0.03))
    best = tuner.best()
    assert best is not None and type(best.observed_cost) is float
    # Other real numbers are numbers (the first version of the check refused them).
    from decimal import Decimal
    from fractions import Fraction

    for cost in (np.array(0.031), Fraction(31, 1000), Decimal("0.032")):
        tuner.tell(tuner.ask(), cost)  # type: ignore[arg-type]
    assert tuner.n_observations == 4


def test_a_subnormal_cost_with_transfer_is_refused_and_nothing_is_told() -> None:
    # 5e-324 / F_r is 0: ln failed with "math domain error" after the cost was counted.
    prior = [PriorTrial(Gains(20.0, 20.0, 10.0, 0.0), 2.0, 0.1),
             PriorTrial(Gains(30.0, 25.0, 20.0, 5.0), 4.0, 0.12)]
    tuner = Tuner(TunerConfig(), seed=5, reference_n=3.0, prior=prior)  # 5e-324 / 3 == 0
    g = tuner.ask()
    with pytest.raises(ValueError, match=r"divided by F_r \(3.0 N\) underflows to 0"):
        tuner.tell(g, 5e-324)
    assert tuner.n_observations == 0
    tuner.tell(g, 0.03)  # and the tuner goes on
    assert tuner.n_observations == 1


def test_aborted_windows_get_a_capped_cost_and_steer_the_search_away() -> None:
    tuner = Tuner(TunerConfig(), seed=5)
    g_bad = Gains(kp=50.0, ki=0.0, kd=100.0, kdd=100.0)
    # Nothing complete yet: the RMSE it measured (or 1 N) is all there is.
    assert tuner.tell_aborted(g_bad, rmse_so_far_n=3.0) == 3.0
    assert tuner.tell_aborted(g_bad) == 1.0
    tuner.tell(Gains(20, 30, 10, 0), 0.03)
    tuner.tell(Gains(10, 10, 10, 10), 0.08)
    # Then 1.5 × the worst complete window (0.08), whatever the aborted one measured:
    # a 40 N oscillation must not flatten the model, and aborted costs never feed the cap.
    for measured in (40.0, 0.01, None, math.inf):
        assert tuner.tell_aborted(g_bad, rmse_so_far_n=measured) == pytest.approx(0.12)
    best = tuner.best()
    assert best is not None and best.gains == Gains(20, 30, 10, 0)


def test_large_fits_take_hyperparameters_from_a_subsample_but_condition_on_all_points() -> None:
    from fcpd.tuner import gp as gp_module

    rng = np.random.default_rng(7)
    X = rng.random((300, 5))
    truth = np.sin(3 * X[:, 0]) + X[:, 1] ** 2 - X[:, 4]
    y = truth + rng.normal(0, 0.05, 300)
    fast = fit_gp(X, y, seed=0, n_restarts=1, warm_theta=None)
    assert len(fast.gp.X_train_) == 300  # the posterior sees every point
    assert gp_module.FIT_SUBSAMPLE_N < 300
    test = rng.random((200, 5))
    truth_test = np.sin(3 * test[:, 0]) + test[:, 1] ** 2 - test[:, 4]
    mean, _ = fast.predict(test)
    assert np.sqrt(np.mean((mean - truth_test) ** 2)) < 0.05


def test_the_incumbent_carries_integral_action_when_any_tried_controller_does() -> None:
    tuner = Tuner(TunerConfig(), seed=0)
    # The lowest window cost belongs to a Ki = 0 controller (it rode on an inherited
    # integral); the incumbent must still be one that can run on its own.
    tried = [(Gains(20, 0, 10, 0), 0.020), (Gains(22, 30, 12, 0), 0.026),
             (Gains(45, 45, 0, 0), 0.2), (Gains(10, 40, 50, 50), 0.06),
             (Gains(30, 8, 30, 10), 0.04), (Gains(21, 0.5, 11, 1), 0.021)]
    for g, c in tried:
        tuner.tell(g, c)
    for refit in (True, False):
        best = tuner.best(refit=refit)
        assert best is not None
        assert best.gains.ki >= 0.1 * 50
    tuner.ask()
    fresh = tuner.best(refit=False)
    assert fresh is not None and fresh.gains == Gains(22, 30, 12, 0)


def test_any_32_bit_seed_works_beyond_the_fit_subsample() -> None:
    """`fcpd run` seeds the tuner from os.urandom; derived seeds must stay valid for
    scikit-learn (a regression: a seed near 2**32 crashed the first fit on a subsample)."""
    rng = np.random.default_rng(3)
    X = rng.uniform(size=(90, 4))
    y = np.sin(3 * X).sum(axis=1) + 0.01 * rng.normal(size=90)
    model = fit_gp(X, y, 2**32 - 1 + 12345, n_restarts=0, warm_theta=None)
    mean, std = model.predict(X[:3])
    assert mean.shape == (3,) and np.all(std >= 0)


def test_hyperparameter_restarts_run_only_in_a_print_s_first_windows() -> None:
    from fcpd.tuner.bo import restarts_for

    cfg = TunerConfig(n_restarts=3, restarts_until_n=30)
    assert [restarts_for(cfg, n) for n in (0, 30, 31, 500)] == [3, 3, 0, 0]
    # The first fit of a print has no previous one to start from: it restarts at any n.
    assert restarts_for(cfg, 500, warm=False) == 3
    tuner = Tuner(TunerConfig(n_restarts=2, restarts_until_n=5, n_initial=2), seed=1)
    seen = []
    for _ in range(8):
        seen.append(tuner._suggest_args()[4])
        g = tuner.ask()
        tuner.tell(g, 0.03 + 0.01 * tuner.space.to_unit(g)[0])
    assert seen == [2, 2, 2, 2, 2, 2, 0, 0]


def test_transfer_restarts_only_on_the_first_fit_when_the_prior_is_large() -> None:
    from fcpd.tuner.bo import PriorTrial

    rng = np.random.default_rng(3)
    prior = [PriorTrial(Gains(*(rng.random(4) * [50, 50, 100, 100])), 0.2,
                        float(0.1 + rng.random())) for _ in range(40)]
    tuner = Tuner(TunerConfig(n_restarts=2, restarts_until_n=30), seed=1, reference_n=0.3,
                  prior=prior)
    seen = []
    for _ in range(3):
        seen.append(tuner._suggest_args()[4])
        g = tuner.ask()
        tuner.tell(g, 0.03)
    # 40 earlier trials: over restarts_until_n from the start, so only the first fit
    # (the zero-shot, with nothing to warm-start from) restarts.
    assert seen == [2, 0, 0]


def test_length_scale_prior_gradient_matches_finite_differences() -> None:
    from fcpd.tuner.gp import make_kernel

    rng = np.random.default_rng(4)
    X = rng.random((12, 5))
    y = np.sin(3 * X[:, 0]) + rng.normal(0, 0.1, 12)
    model = fit_gp(X, y, seed=0, n_restarts=0, warm_theta=None, time_aware=True,
                   prior_inputs=4)
    gp = model.gp
    theta = make_kernel(5, time_aware=True).theta + 0.1
    value, grad = gp.log_marginal_likelihood(theta, eval_gradient=True)
    for k in range(len(theta)):
        step = np.zeros_like(theta)
        step[k] = 1e-6
        fd = (gp.log_marginal_likelihood(theta + step)
              - gp.log_marginal_likelihood(theta - step)) / 2e-6
        assert grad[k] == pytest.approx(fd, rel=1e-4, abs=1e-5)
    # The prior is on the gains' length scales only: not on the time or F_r columns.
    mask = gp._prior_mask(gp.kernel_)
    assert mask.sum() == 4
    from sklearn.gaussian_process import GaussianProcessRegressor

    from fcpd.tuner.gp import LENGTH_SCALE_PRIOR_MEDIAN, LENGTH_SCALE_PRIOR_SIGMA

    plain = GaussianProcessRegressor(kernel=gp.kernel_, alpha=1e-10, optimizer=None).fit(
        gp.X_train_, gp.y_train_)
    d = (theta - math.log(LENGTH_SCALE_PRIOR_MEDIAN)) * mask
    assert value == pytest.approx(plain.log_marginal_likelihood(theta)
                                  - 0.5 * float(d @ d) / LENGTH_SCALE_PRIOR_SIGMA**2)


def test_length_scale_prior_keeps_a_thin_fit_off_the_upper_bound() -> None:
    from fcpd.tuner.gp import LENGTH_SCALE_PRIOR_MEDIAN, MapGaussianProcessRegressor

    # Ten windows where only the first gain matters: the plain maximum-likelihood fit
    # calls the others irrelevant (length scales 9.4-10, the bound is 10), the MAP fit
    # keeps them within two prior widths of its median (measured: 1.7-2.0).
    rng = np.random.default_rng(7)
    X = rng.random((10, 4))
    y = np.log(0.03 * (1 + 8 * (X[:, 0] - 0.4) ** 2)) + rng.normal(0, 0.03, 10)
    fitted = fit_gp(X, y, seed=0, n_restarts=2, warm_theta=None, prior_inputs=4)
    ls_map = np.exp(fitted.theta[1:5])
    assert isinstance(fitted.gp, MapGaussianProcessRegressor)
    import fcpd.tuner.gp as gpm

    old = gpm.LENGTH_SCALE_PRIOR_SIGMA
    try:
        gpm.LENGTH_SCALE_PRIOR_SIGMA = 1e6  # a flat prior: the plain ML fit
        flat = fit_gp(X, y, seed=0, n_restarts=2, warm_theta=None, prior_inputs=4)
    finally:
        gpm.LENGTH_SCALE_PRIOR_SIGMA = old
    ls_flat = np.exp(flat.theta[1:5])
    assert ls_flat[1:].min() > 5.0
    assert ls_map[1:].max() < LENGTH_SCALE_PRIOR_MEDIAN * math.exp(2.0)


def test_the_tuner_fits_with_the_length_scale_prior_unless_turned_off() -> None:
    def run(cfg: TunerConfig) -> np.ndarray:
        tuner = Tuner(cfg, seed=2)
        rng = np.random.default_rng(2)
        for _ in range(10):
            g = tuner.ask()
            x = tuner.space.to_unit(g)
            tuner.tell(g, 0.03 * (1 + 8 * (x[0] - 0.4) ** 2) * math.exp(rng.normal(0, 0.03)))
        assert tuner._theta is not None
        scales: np.ndarray = np.exp(tuner._theta[1:5])  # the gains' length scales
        return scales

    base = dict(model_drift=False, min_ki_fraction=0.0, integral_time_max_s=None)
    with_prior = run(TunerConfig(**base))
    without = run(TunerConfig(**base, length_scale_prior=False))
    # Only Kp matters: plain ML calls some other gain irrelevant (its length scale at the
    # bound, 10); the prior keeps every one near the unit cube's scale.
    assert without[1:].max() > 5.0
    assert with_prior[1:].max() < 4.0


def test_a_tuner_pickled_mid_run_goes_on_with_the_same_proposals() -> None:
    # The way to keep a harness's tuning run across processes (docs/tuner.md, Python API).
    import pickle

    tuner = Tuner(TunerConfig(), seed=3)
    rng = np.random.default_rng(3)
    centre = np.array([0.45, 0.3, 0.1, 0.05])
    for _ in range(7):
        g = tuner.ask()
        tuner.tell(g, quadratic_cost(tuner.space, centre, rng, g))
    copy = pickle.loads(pickle.dumps(tuner))
    for _ in range(3):
        a, b = tuner.ask(), copy.ask()
        assert a == b
        cost = quadratic_cost(tuner.space, centre, rng, a)
        tuner.tell(a, cost)
        copy.tell(b, cost)
    best, other = tuner.best(), copy.best()
    assert best is not None and other is not None and best.gains == other.gains


def test_a_cost_that_overflows_once_divided_by_f_r_is_refused() -> None:
    # 1e307 / 0.01 is inf: modelled as ln(inf), it broke the model after being counted.
    prior = [PriorTrial(Gains(20.0, 20.0, 10.0, 0.0), 0.02, 0.1),
             PriorTrial(Gains(30.0, 25.0, 20.0, 5.0), 0.04, 0.12)]
    tuner = Tuner(TunerConfig(), seed=5, reference_n=0.01, prior=prior)
    g = tuner.ask()
    with pytest.raises(ValueError, match="divided by F_r is not a finite number"):
        tuner.tell(g, 1e307)
    assert tuner.n_observations == 0
